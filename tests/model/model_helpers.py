"""Helpers for the model tests: Scenes from golden inputs, random masked Scenes."""
import numpy as np

from dtpp_jax.scene import Scene


def _nonzero(x):
    return np.any(x != 0, axis=-1)


def scene_from_golden(d: dict) -> Scene:
    """The Scene of a golden file's inputs, masks derived as the nuPlan reader does
    (agent valid iff its present x, y, heading, vx, vy are not all 0; map points valid iff
    x, y are not both 0)."""
    agents = d["input/neighbor_agents_past"][0]
    agents_valid = _nonzero(agents[:, -1, :5])
    lanes, crosswalks = d["input/map_lanes"][0], d["input/map_crosswalks"][0]
    route = d["input/route_lanes"][0]
    return Scene(
        ego_past=d["input/ego_agent_past"][0], agents_past=agents,
        agents_past_valid=_nonzero(agents) & agents_valid[:, None], agents_valid=agents_valid,
        lanes=lanes, lanes_valid=_nonzero(lanes[..., :2]), crosswalks=crosswalks,
        crosswalks_valid=_nonzero(crosswalks[..., :2]), route_lanes=route,
        route_lanes_valid=_nonzero(route[..., :2]), paths=np.zeros((3, 1500, 4), np.float32),
        paths_valid=np.zeros((3, 1500), bool), speed_limit=np.float32(15.0))


def golden_state(d: dict) -> dict:
    """The reference state dict ("encoder/...", "decoder/...") stored under param/."""
    return {k[len("param/"):]: v for k, v in d.items() if k.startswith("param/")}


def random_scene(cfg, seed: int) -> Scene:
    """A random Scene with a mix of valid and padded agents, lane points and crosswalks.

    Agents 0..A-1: about a quarter padded (never agent 0), some valid agents miss early
    history steps; lanes: a few padded lanes and a padded tail on some; one crosswalk padded.
    Values under masked entries are random too (the model must ignore them).
    """
    s = cfg.scene
    rng = np.random.default_rng(seed)
    f = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    agents_valid = rng.random(s.num_agents) > 0.25
    agents_valid[0] = True
    past_valid = np.ones((s.num_agents, s.history_steps), bool)
    past_valid[1::3, :5] = False  # late first observation
    past_valid &= agents_valid[:, None]
    lanes_valid = np.ones((s.num_lanes, s.lane_points), bool)
    lanes_valid[-5:] = False
    lanes_valid[3::4, 33:] = False  # short lanes: their tail chunks are padding
    crosswalks_valid = np.ones((s.num_crosswalks, s.crosswalk_points), bool)
    crosswalks_valid[-1] = False
    agents = f(s.num_agents, s.history_steps, 11)
    agents[..., 6:8] = np.abs(agents[..., 6:8]) + 1.0  # length, width
    return Scene(ego_past=f(s.history_steps, 7), agents_past=agents, agents_past_valid=past_valid,
                 agents_valid=agents_valid, lanes=f(s.num_lanes, s.lane_points, 7) * 5,
                 lanes_valid=lanes_valid, crosswalks=f(s.num_crosswalks, s.crosswalk_points, 3) * 5,
                 crosswalks_valid=crosswalks_valid,
                 route_lanes=f(s.num_route_lanes, s.route_points, 3),
                 route_lanes_valid=np.ones((s.num_route_lanes, s.route_points), bool),
                 paths=np.zeros((s.num_paths, s.path_samples, 4), np.float32),
                 paths_valid=np.zeros((s.num_paths, s.path_samples), bool),
                 speed_limit=np.float32(15.0))


def randomise_masked(scene: Scene, seed: int) -> Scene:
    """The same Scene with fresh random values (incl. huge ones) under every masked entry."""
    rng = np.random.default_rng(seed)

    def noisy(values, valid):
        values = np.asarray(values)
        noise = (rng.normal(size=values.shape) * 1e3).astype(np.float32)
        return np.where(np.asarray(valid)[..., None], values, noise)

    past_valid = np.asarray(scene.agents_past_valid) & np.asarray(scene.agents_valid)[:, None]
    return scene.replace(agents_past=noisy(scene.agents_past, past_valid),
                         lanes=noisy(scene.lanes, scene.lanes_valid),
                         crosswalks=noisy(scene.crosswalks, scene.crosswalks_valid))


def random_tree(rng, branches: int, steps: int) -> np.ndarray:
    """(M, T, 6) plausible ego branches [x, y, yaw, v, a, curvature]."""
    speed = rng.uniform(0, 12, size=(branches, 1)) + rng.normal(size=(branches, steps)) * 0.3
    x = np.cumsum(speed * 0.1, axis=1)
    y = rng.normal(size=(branches, 1)) * 0.02 * x ** 2 / 10
    yaw = rng.normal(size=(branches, steps)) * 0.05
    accel = rng.normal(size=(branches, steps))
    curvature = rng.normal(size=(branches, steps)) * 0.01
    return np.stack([x, y, yaw, speed, accel, curvature], axis=-1).astype(np.float32)
