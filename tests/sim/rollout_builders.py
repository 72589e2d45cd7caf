"""Hand-made rollouts on a straight two-lane road, shared by the metric tests.

Road: lane 0 runs +x along y = 0, lane 1 runs -x along y = 3.5 (both half width 1.75), from
x = -50 to 250. No intersection, one unused drivable polygon. T = 80 steps of 0.1 s, N = 3
object slots. Every builder returns numpy arrays; `make_rollout` validates.
"""
import numpy as np

from dtpp_jax.sim.metrics import MetricMap, Rollout, STATIC, VEHICLE

T = 80
N = 3
DT = 0.1
TIME = np.arange(T) * DT
EGO_LENGTH, EGO_WIDTH, REAR_TO_CENTRE = 5.176, 2.297, 1.461


def road_map(polygon=None):
    x = np.linspace(-50.0, 250.0, 61)
    forward = np.stack([x, np.zeros_like(x)], axis=-1)
    backward = np.stack([x[::-1], np.full_like(x, 3.5)], axis=-1)
    polygons = np.zeros((1, 4, 2), np.float32)
    polygons_valid = np.zeros((1, 4), bool)
    if polygon is not None:
        polygons[0], polygons_valid[0] = polygon, True
    return MetricMap(
        lane_centerlines=np.stack([forward, backward]).astype(np.float32),
        lane_half_widths=np.full((2, 61), 1.75, np.float32),
        lane_valid=np.ones((2, 61), bool), lane_in_intersection=np.zeros((2,), bool),
        drivable_polygons=polygons, drivable_polygons_valid=polygons_valid)


def ego_from_xy(x, y, v=None, accel=None):
    """Rear-axle ego rows (T, 6) from positions (T,); heading and speeds by finite differences
    unless given (the heading follows the motion when moving forward)."""
    x, y = np.broadcast_to(x, (T,)).astype(np.float64), np.broadcast_to(y, (T,)).astype(np.float64)
    dx, dy = np.gradient(x, DT), np.gradient(y, DT)
    moving = np.hypot(dx, dy) > 1e-6
    # Hold the last heading while standing still.
    last_moving = np.maximum.accumulate(np.where(moving, np.arange(T), 0))
    yaw = np.where(moving[last_moving], np.arctan2(dy, dx)[last_moving], 0.0)
    speed = np.hypot(dx, dy) if v is None else np.broadcast_to(v, (T,))
    accel = np.gradient(speed, DT) if accel is None else np.broadcast_to(accel, (T,))
    yaw_rate = np.gradient(np.unwrap(yaw), DT)
    return np.stack([x, y, yaw, speed, accel, yaw_rate], axis=-1).astype(np.float32)


def straight_ego(x0=0.0, v=10.0, y=0.0, accel=0.0):
    """Constant-acceleration ego along +x (speed clipped at 0, heading 0)."""
    speed = np.maximum(v + accel * TIME, 0.0)
    x = x0 + np.concatenate([[0.0], np.cumsum(speed[:-1] * DT)])
    a = np.where(speed > 0, accel, 0.0)
    return np.stack([x, np.full(T, y), np.zeros(T), speed, a, np.zeros(T)], axis=-1).astype(np.float32)


def object_track(x, y, yaw=0.0, vx=0.0, vy=0.0, length=4.5, width=2.0):
    """Object rows (T, 7) from positions (T,) or scalars, with the given velocity."""
    cols = [np.broadcast_to(np.asarray(c, np.float64), (T,)) for c in (x, y, yaw, vx, vy, length, width)]
    return np.stack(cols, axis=-1).astype(np.float32)


def moving_object(x0, y0, vx, vy=0.0, yaw=None, length=4.5, width=2.0):
    """Constant-velocity object from (x0, y0) (box centre)."""
    yaw = np.arctan2(vy, vx) if yaw is None else yaw
    return object_track(x0 + vx * TIME, y0 + vy * TIME, yaw, vx, vy, length, width)


def make_rollout(ego, objects=(), types=(), valid=None, expert=None, speed_limit=15.0,
                 speed_limit_valid=True, lane_map=None):
    """Rollout with up to N objects (padded invalid); the route is lane 0's centreline."""
    tracks = np.zeros((N, T, 7), np.float32)
    kinds = np.zeros((N,), np.int32)
    mask = np.zeros((N, T), bool)
    for i, (track, kind) in enumerate(zip(objects, types)):
        tracks[i], kinds[i] = track, kind
        mask[i] = True if valid is None else valid[i]
    lane_map = road_map() if lane_map is None else lane_map
    expert = straight_ego(0.0, 10.0)[:, :3] if expert is None else expert
    return Rollout(
        ego=ego, objects=tracks, object_types=kinds, objects_valid=mask,
        expert=np.asarray(expert, np.float32),
        speed_limit=np.broadcast_to(np.float32(speed_limit), (T,)).copy(),
        speed_limit_valid=np.broadcast_to(speed_limit_valid, (T,)).copy(),
        route=np.asarray(lane_map.lane_centerlines[0]), route_valid=np.ones((61,), bool),
        map=lane_map).validate()


def stack(rollouts):
    """Stack rollouts into one batched Rollout (leading axis B)."""
    import jax
    return jax.tree_util.tree_map(lambda *xs: np.stack(xs), *rollouts)


__all__ = ["T", "N", "DT", "TIME", "VEHICLE", "STATIC", "road_map", "ego_from_xy", "straight_ego",
           "object_track", "moving_object", "make_rollout", "stack"]
