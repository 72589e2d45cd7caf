"""dtpp_jax.geometry (angles, frames) and dtpp_jax.masked, on numpy and on JAX arrays."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtpp_jax import geometry
from dtpp_jax.masked import masked_mean

ANGLES = [-np.pi, np.pi, 3 * np.pi, -3 * np.pi, -0.1, 7.0, 0.0, np.nextafter(np.pi, 4.0)]


@pytest.mark.parametrize("xp", [np, jnp])
def test_wrap_angle_lands_in_half_open_range_and_keeps_the_direction(xp):
    angles = xp.asarray(ANGLES, xp.float32)
    wrapped = geometry.wrap_angle(angles)
    assert isinstance(wrapped, np.ndarray if xp is np else jax.Array)
    assert wrapped.dtype == np.float32
    wrapped = np.asarray(wrapped)
    assert np.all(wrapped > -np.pi) and np.all(wrapped <= np.float32(np.pi))
    np.testing.assert_allclose(np.cos(wrapped), np.cos(np.asarray(ANGLES)), atol=1e-6)
    np.testing.assert_allclose(np.sin(wrapped), np.sin(np.asarray(angles)), atol=1e-6)


def test_wrap_angle_numpy_and_jax_agree_and_match_atan2_inside_the_range():
    angles = np.linspace(-20.0, 20.0, 4001).astype(np.float32)
    host = geometry.wrap_angle(angles)
    traced = np.asarray(jax.jit(geometry.wrap_angle)(jnp.asarray(angles)))
    np.testing.assert_allclose(host, traced, atol=2e-6)
    np.testing.assert_allclose(np.asarray(geometry.wrap_angle_atan2(jnp.asarray(angles))), host,
                               atol=5e-6)
    np.testing.assert_array_equal(jax.grad(lambda a: geometry.wrap_angle(a))(0.5), 1.0)


@pytest.mark.parametrize("xp", [np, jnp])
def test_frame_changes_invert_each_other(xp):
    rng = np.random.default_rng(0)
    poses = xp.asarray(rng.uniform(-50, 50, (4, 7, 3)).astype(np.float32))
    pose = xp.asarray(np.array([3.0, -2.0, 2.5], np.float32))
    local = geometry.poses_to_frame(poses, pose)
    back = np.asarray(geometry.poses_from_frame(local, pose))
    np.testing.assert_allclose(back[..., :2], np.asarray(poses)[..., :2], atol=1e-4)
    np.testing.assert_allclose(np.cos(back[..., 2] - np.asarray(poses)[..., 2]), 1.0, atol=1e-6)
    # the pose itself is the origin, heading 0, of its own frame
    np.testing.assert_allclose(np.asarray(geometry.poses_to_frame(pose, pose)), 0.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(geometry.points_to_frame(poses[..., :2], pose)),
                               np.asarray(local)[..., :2])
    vectors = np.asarray(poses)[..., :2]
    np.testing.assert_allclose(
        np.asarray(geometry.rotate(geometry.vectors_to_frame(vectors, 0.7), 0.7)), vectors,
        atol=1e-4)


def test_masked_mean_ignores_masked_values_even_when_not_finite():
    values = jnp.array([[1.0, jnp.nan], [3.0, jnp.inf]])
    mask = jnp.array([[True, False], [True, False]])
    assert float(masked_mean(values, mask)) == 2.0
    assert float(masked_mean(values, jnp.zeros_like(mask))) == 0.0
    assert float(masked_mean(jnp.arange(4.0), jnp.array(True))) == 1.5  # broadcast mask
    grad = jax.grad(lambda v: masked_mean(v, mask))(jnp.ones((2, 2)))
    np.testing.assert_array_equal(grad, [[0.5, 0.0], [0.5, 0.0]])
