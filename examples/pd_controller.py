"""A new controller in ftcjax: an init/step pair, a gains pytree and one register_controller call."""
import jax.numpy as jnp

import ftcjax
from ftcjax.params import GainsJSON
from ftcjax.types import pytree


@pytree
class PDGains(GainsJSON):
    kp: jnp.ndarray        # position gain, 1/s^2
    kd: jnp.ndarray        # velocity gain, 1/s
    katt: jnp.ndarray      # attitude gain, 1/s^2
    krate: jnp.ndarray     # body-rate gain, 1/s

    @classmethod
    def default(cls, dtype=None):
        return cls(*(jnp.asarray(v, dtype) for v in (2.0, 2.5, 60.0, 12.0)))

    def validate(self, nb=0):
        return self


def pd_init(cfg, g, info, x0, ref0):
    return jnp.zeros(())                                     # no internal state


def pd_step(cfg, g, info, state, x, ref, t):
    e3 = jnp.array([0.0, 0.0, 1.0])
    acc = ref.acc - g.kp * (x.pos_w - ref.pos) - g.kd * (x.vel_w - ref.vel)   # wanted, earth frame
    f = info.g * e3 - acc                                     # specific thrust along -z_b (Eq. 12)
    zb = ftcjax.quaternion.rotate(x.quat, e3)                 # body z axis in the earth frame
    u_t = jnp.dot(f, zb) / info.kt0
    z_des = ftcjax.quaternion.rotate_inv(x.quat, f / jnp.linalg.norm(f))   # wanted z axis, body frame
    dw = g.katt * jnp.cross(e3, z_des) - g.krate * x.omega_b  # tilt toward it, damp the rates
    return jnp.concatenate([u_t[None], dw / info.K_omega0]), state, {}


ftcjax.register_controller(ftcjax.ControllerSpec(
    "pd_example", pd_init, pd_step, PDGains, tunable=("kp", "kd", "katt", "krate")))

if __name__ == "__main__":
    cfg = ftcjax.SimConfig(dt=1e-3, duration=10.0, controller="pd_example")
    sc = ftcjax.Scenario.case1().replace(ref=ftcjax.Reference.step((2.0, -1.0, -3.0)))
    log = ftcjax.rollout(cfg, PDGains.default(), sc)
    print("final error", float(ftcjax.metrics.final_error(log)), "m")
