import jax.numpy as jnp
import numpy as np

from ftcjax import quaternion as Q
from ftcjax.disturbances import com_moment_b, drag_force_b, wind_velocity
from ftcjax.params import DisturbanceParams, PlantParams


def test_wind_step_at_8s():
    d = DisturbanceParams.paper()
    np.testing.assert_array_equal(wind_velocity(8.0, d), [0, 0, 0])
    np.testing.assert_array_equal(wind_velocity(8.001, d), [5, 5, 0])


def test_drag_opposes_airspeed_and_is_quadratic():
    d = DisturbanceParams.paper()
    q = Q.from_euler(jnp.asarray([0.2, -0.1, 0.7]))
    v = jnp.asarray([2.0, -1.0, 0.5])
    F = drag_force_b(0.0, v, q, d)                     # before the wind: airspeed = own velocity
    v_b = np.asarray(Q.rotate_inv(q, v))
    np.testing.assert_allclose(F, -0.5 * 1.225 * np.array([0.02, 0.02, 0.04]) * v_b * np.abs(v_b), rtol=1e-14)
    assert np.all(np.asarray(F) * v_b <= 0)
    F2 = drag_force_b(0.0, 2 * v, q, d)
    np.testing.assert_allclose(F2, 4 * np.asarray(F), rtol=1e-14)
    # hovering in the wind: the wind pushes along itself
    F3 = drag_force_b(9.0, jnp.zeros(3), Q.identity(), d)
    assert F3[0] > 0 and F3[1] > 0 and abs(float(F3[2])) == 0


def test_com_moment_literal_and_physical():
    p, d = PlantParams.paper(), DisturbanceParams.paper()
    u = jnp.asarray([1.0, 0.2, -0.1, 0.05])
    np.testing.assert_allclose(com_moment_b(u, p, d, "literal"), [5.0 * 0.03 * 0.2, 5.0 * 0.03 * -0.1, 0.0])
    # physical: P_C x (0, 0, T) with T = kf u_t (docs/readings.md, CoM offset)
    np.testing.assert_allclose(com_moment_b(u, p, d, "physical"), np.cross([0.03, 0.03, 0], [0, 0, 5.0]))
    np.testing.assert_array_equal(com_moment_b(u, p, d, "none"), 0.0)
