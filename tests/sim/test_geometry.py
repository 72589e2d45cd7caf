"""Oriented-box SAT against an exact polygon oracle, polylines, polygons, Savitzky-Golay."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtpp_jax.sim import geometry, savgol

_OVERLAP = jax.jit(geometry.boxes_overlap)


def _corners(box):
    x, y, yaw, length, width = box
    f = np.array([np.cos(yaw), np.sin(yaw)]) * length / 2
    l = np.array([-np.sin(yaw), np.cos(yaw)]) * width / 2  # noqa: E741
    c = np.array([x, y])
    return np.stack([c + f + l, c + f - l, c - f - l, c - f + l])


def _segments_cross(p1, p2, q1, q2):
    def orient(a, b, c):
        return np.sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
    return (orient(p1, p2, q1) != orient(p1, p2, q2)) and (orient(q1, q2, p1) != orient(q1, q2, p2))


def _inside(point, corners):
    def cross(u, v):
        return u[0] * v[1] - u[1] * v[0]
    signs = [np.sign(cross(corners[(i + 1) % 4] - corners[i], point - corners[i])) for i in range(4)]
    return all(s <= 0 for s in signs) or all(s >= 0 for s in signs)


def _oracle_overlap(a, b):
    """Convex polygons intersect iff edges cross or one contains a vertex of the other."""
    ca, cb = _corners(a), _corners(b)
    if any(_segments_cross(ca[i], ca[(i + 1) % 4], cb[j], cb[(j + 1) % 4])
           for i in range(4) for j in range(4)):
        return True
    return _inside(ca[0], cb) or _inside(cb[0], ca)


def test_sat_matches_the_exact_oracle_on_random_boxes():
    rng = np.random.default_rng(0)
    boxes_a = np.column_stack([rng.uniform(-4, 4, 400), rng.uniform(-4, 4, 400),
                               rng.uniform(-np.pi, np.pi, 400), rng.uniform(0.5, 5, 400),
                               rng.uniform(0.5, 3, 400)])
    boxes_b = np.column_stack([rng.uniform(-4, 4, 400), rng.uniform(-4, 4, 400),
                               rng.uniform(-np.pi, np.pi, 400), rng.uniform(0.5, 5, 400),
                               rng.uniform(0.5, 3, 400)])
    got = np.asarray(jax.jit(jax.vmap(geometry.boxes_overlap))(jnp.asarray(boxes_a, jnp.float32),
                                                               jnp.asarray(boxes_b, jnp.float32)))
    expected = np.array([_oracle_overlap(a, b) for a, b in zip(boxes_a, boxes_b)])
    assert 0.2 < expected.mean() < 0.8  # both outcomes well represented
    np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("box_b, expected", [
    ((2.4, 0.0, 0.0, 1.0, 1.0), True),     # 0.1 m interpenetration along x
    ((2.6, 0.0, 0.0, 1.0, 1.0), False),    # 0.1 m apart
    # Diagonal squares whose bounding boxes overlap but which do not touch.
    ((2.6, 2.6, np.pi / 4, 2.0, 2.0), False),
    ((2.2, 2.2, np.pi / 4, 2.0, 2.0), True),
    ((0.0, 0.0, 1.0, 0.1, 0.1), True),     # fully inside
    ((0.0, 1.6, 0.0, 5.0, 0.0), False),    # a zero-width segment just beside
    ((0.0, 1.4, 0.0, 5.0, 0.0), True),     # ... and just inside
])
def test_sat_known_cases(box_b, expected):
    box_a = jnp.array([0.0, 0.0, 0.0, 4.0, 3.0], jnp.float32)
    assert bool(_OVERLAP(box_a, jnp.asarray(box_b, jnp.float32))) is expected


def test_projection_on_a_padded_polyline():
    points = jnp.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [99.0, 99.0]], jnp.float32)
    valid = jnp.array([True, True, True, False])
    project = jax.jit(geometry.project_to_polyline)
    left = project(jnp.array([4.0, 1.5]), points, valid)
    np.testing.assert_allclose([left["distance"], left["s"], left["lateral"]], [1.5, 4.0, 1.5], atol=1e-5)
    right = project(jnp.array([11.0, 6.0]), points, valid)  # right of the northbound leg
    np.testing.assert_allclose([right["s"], right["lateral"], right["heading"]],
                               [16.0, -1.0, np.pi / 2], atol=1e-5)
    far = project(jnp.array([99.0, 98.0]), points, valid)  # close to the padding point only
    assert float(far["distance"]) > 50.0


def test_point_in_padded_polygon_and_boundary_distance():
    square = jnp.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0], [50.0, 50.0]], jnp.float32)
    valid = jnp.array([True, True, True, True, False])
    inside = jax.jit(jax.vmap(geometry.point_in_polygon, in_axes=(0, None, None)))
    points = jnp.array([[2.0, 2.0], [5.0, 2.0], [2.0, -0.5], [3.9, 3.9], [30.0, 30.0]])
    np.testing.assert_array_equal(inside(points, square, valid), [True, False, False, True, False])
    boundary = geometry.distance_to_polygon_boundary(jnp.array([6.0, 2.0]), square, valid)
    np.testing.assert_allclose(boundary, 2.0)
    assert not bool(geometry.point_in_polygon(jnp.array([1.0, 0.5]), square[:2], valid[:2]))


@pytest.mark.parametrize("window, order, deriv", [(5, 2, 1), (5, 3, 2), (15, 2, 1), (7, 2, 0)])
def test_savgol_matches_scipy_interp_mode_for_odd_windows(window, order, deriv):
    signal = pytest.importorskip("scipy.signal")
    x = np.random.default_rng(1).normal(size=60).cumsum()
    expected = signal.savgol_filter(x, window, order, deriv=deriv, delta=0.1, mode="interp")
    got = savgol.savgol_filter(jnp.asarray(x, jnp.float32), window, order, deriv=deriv, delta=0.1)
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-3 * np.abs(expected).max())


def test_savgol_is_exact_on_polynomials_of_its_order_even_window():
    t = np.arange(40) * 0.1
    quadratic = 1.0 - 2.0 * t + 0.7 * t ** 2
    # As scipy: the even window's fit is evaluated half a sample after i in the interior,
    # at the sample itself in the first and last 4 outputs.
    at = t + np.where((np.arange(40) >= 4) & (np.arange(40) < 36), 0.05, 0.0)
    np.testing.assert_allclose(savgol.savgol_filter(jnp.asarray(quadratic, jnp.float32), 8, 2),
                               1.0 - 2.0 * at + 0.7 * at ** 2, atol=1e-4)
    np.testing.assert_allclose(savgol.savgol_filter(jnp.asarray(quadratic, jnp.float32), 8, 2,
                                                    deriv=1, delta=0.1), -2.0 + 1.4 * at, atol=2e-3)
    cubic = t ** 3
    np.testing.assert_allclose(savgol.savgol_matrix(40, 5, 3, deriv=2, delta=0.1) @ cubic, 6 * t, atol=1e-2)
    # A window longer than the signal shrinks to it (and still reproduces a line).
    np.testing.assert_allclose(savgol.savgol_matrix(4, 15, 2) @ t[:4], t[:4], atol=1e-5)
