"""Scenarios: everything about one simulated flight except the controller's gains.

A ``Scenario`` bundles the true plant, the disturbances, the reference, the initial state and the
nominal coefficients the controller is told. ``Scenario.case1()``, ``.case2()`` and ``.circle()``
are the paper's settings. ``stack`` turns a list of scenarios into a batch (leading sample axis).
"""

from __future__ import annotations

import functools
import json
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .model import hover_state
from .params import DisturbanceParams, NominalCoeffs, PlantParams, check_finite_leaves
from .references import Reference
from .types import PlantState, is_concrete, pytree

QUAT_NORM_TOL = 1e-6   # |norm - 1| accepted for x0.quat (from_euler gives ~1e-16)

__all__ = ["Scenario", "stack", "batch_size", "index", "first_rows", "pad_rows", "read_waypoints", "SCENARIO_NAMES",
           "DURATIONS"]

SCENARIO_NAMES = ("case1", "case2", "circle", "slalom")
# How long each named scenario is flown to reproduce it (s; docs/readings.md, Durations): Case 2
# for two periods of its y oscillation after the take-off, the circle for four turns.
DURATIONS = {"case1": 20.0, "case2": 28.0, "circle": 26.0, "slalom": 20.0}

# Timed waypoints of the slalom (s; m, earth frame z down): in no figure of the paper.
SLALOM_TIMES = (0.0, 3.0, 5.5, 8.0, 10.5, 13.0, 15.5, 18.0, 20.0)
SLALOM_POINTS = ((0.0, 0.0, 0.0), (4.0, 3.0, -2.0), (8.0, -3.0, -3.0), (12.0, 3.0, -4.0), (16.0, -3.0, -5.0),
                 (12.0, -6.0, -4.0), (6.0, -2.0, -3.0), (2.0, 2.0, -2.5), (0.0, 0.0, -2.0))


@pytree
class Scenario:
    """plant: the true plant; dist: disturbances; ref: the reference; x0: the initial state;
    coeffs: the nominal coefficients the controller is told; sensors: the measurement model
    (``sensors.SensorParams``; None: the controller sees the true state); faults: motor faults of
    the true plant (``faults.FaultParams``; None: healthy)."""

    plant: PlantParams
    dist: DisturbanceParams
    ref: Reference
    x0: PlantState
    coeffs: NominalCoeffs
    sensors: Any = None
    faults: Any = None

    @classmethod
    def case1(cls, dtype=None):
        """Section V Case 1: step to [10, 10, -5] m from rest at the origin, wind step (5, 5, 0)
        m/s at 8 s with drag, CoM offset (literal Eq. 67), the proposed true plant (docs/readings.md)."""
        plant = PlantParams.paper(dtype)
        return cls(plant=plant, dist=DisturbanceParams.paper(dtype), ref=Reference.step(dtype=dtype),
                   x0=hover_state(plant), coeffs=NominalCoeffs.paper(dtype))

    @classmethod
    def case2(cls, dtype=None):
        """Section V Case 2: take-off and figure-eight (Eq. 69) under the same disturbances."""
        plant = PlantParams.paper(dtype)
        return cls(plant=plant, dist=DisturbanceParams.paper(dtype), ref=Reference.figure8(dtype),
                   x0=hover_state(plant), coeffs=NominalCoeffs.paper(dtype))

    @classmethod
    def circle(cls, dtype=None):
        """Section VI experiment: climb, hover, circle (Eq. 70) with the experiment's identified
        coefficients on the 550 g plant of ``PlantParams.experiment``. Still air (drag on the
        vehicle's own speed, no wind) and a 1 cm CoM offset stand in for the lab."""
        plant = PlantParams.experiment(dtype)
        d = DisturbanceParams.paper(dtype)
        z3 = jnp.zeros_like(d.wind_w)
        dist = d.replace(wind_w=z3, P_C=jnp.asarray([0.01, 0.01, 0.0], d.P_C.dtype))
        return cls(plant=plant, dist=dist, ref=Reference.circle(dtype), x0=hover_state(plant),
                   coeffs=NominalCoeffs.experiment(dtype))

    @classmethod
    def slalom(cls, dtype=None):
        """A minimum-snap slalom through 9 timed waypoints over 20 s (``Reference.waypoints``; peak
        speed 4.2 m/s, peak acceleration 4.3 m/s^2, climbing to 5 m and back to 2 m) under the
        Case 1/2 plant and disturbances: a trajectory nobody tuned on."""
        plant = PlantParams.paper(dtype)
        ref = Reference.waypoints(SLALOM_TIMES, SLALOM_POINTS, dtype=dtype)
        return cls(plant=plant, dist=DisturbanceParams.paper(dtype), ref=ref, x0=hover_state(plant),
                   coeffs=NominalCoeffs.paper(dtype))

    @classmethod
    def named(cls, name, dtype=None):
        """A built-in scenario by name (``SCENARIO_NAMES``): ``case1``, ``case2``, ``circle``,
        ``slalom``."""
        if name not in SCENARIO_NAMES:
            raise ValueError(f"scenario must be one of {SCENARIO_NAMES}, got {name!r}")
        return getattr(cls, name)(dtype)

    @classmethod
    def from_spec(cls, spec: str, dtype=None):
        """The scenario one ``--scenario`` value names, the one grammar of every command: a
        built-in name (``named``) or a waypoint file ``FILE.json`` holding
        ``{"times": [t0, t1, ...], "points": [[x, y, z], ...]}``, the minimum-snap trajectory
        through them (``Reference.waypoints``) flown on the Case 2 plant and disturbances. A
        malformed file is refused with a ValueError naming the file and the key or row that is
        wrong."""
        if not isinstance(spec, str):
            raise ValueError(f"scenario must be a name or a FILE.json, got {spec!r}")
        if spec in SCENARIO_NAMES:
            return cls.named(spec, dtype)
        if not spec.endswith(".json"):
            raise ValueError(f"scenario must be one of {', '.join(SCENARIO_NAMES)} or a FILE.json, got {spec!r}")
        times, points = read_waypoints(spec)
        try:
            ref = Reference.waypoints(times, points, dtype=dtype)
        except (ValueError, TypeError) as e:
            raise ValueError(f"{spec}: {e}") from None
        return cls.case2(dtype).replace(ref=ref)

    def validate(self, nb: int = 0):
        """Check shapes and (concrete) values; ``nb`` leading axes are sample axes."""
        if nb:
            batch_size(self)
        self.plant.validate(nb)
        self.dist.validate(nb)
        self.ref.validate(nb)
        self.coeffs.validate(nb)
        if self.sensors is not None:
            self.sensors.validate(nb)
        if self.faults is not None:
            self.faults.validate(nb)
        for name, shape in (("pos_w", (3,)), ("vel_w", (3,)), ("quat", (4,)), ("omega_b", (3,)),
                            ("u_a", (4,))):
            if tuple(np.shape(getattr(self.x0, name)))[nb:] != shape:
                raise ValueError(f"Scenario.x0.{name} must have shape {shape}, "
                                 f"got {tuple(np.shape(getattr(self.x0, name)))}")
        check_finite_leaves("Scenario.x0", self.x0)
        if is_concrete(self.x0.quat):
            n = np.linalg.norm(np.asarray(self.x0.quat, np.float64), axis=-1)
            if not np.all(np.abs(n - 1.0) <= QUAT_NORM_TOL):
                raise ValueError(f"Scenario.x0.quat must be a unit quaternion (norm within {QUAT_NORM_TOL:g} of 1), "
                                 f"got norm {n.min() if n.size > 1 else float(n):.6g}; normalise it "
                                 "(ftcjax.quaternion.normalize)")
        if is_concrete(self.x0.u_a) and not np.all(np.asarray(self.x0.u_a) >= 0):
            raise ValueError(f"Scenario.x0.u_a (motor throttles after the lag, Eq. 68) must be >= 0, "
                             f"got {np.asarray(self.x0.u_a)}")
        return self

    @property
    def dtype(self):
        return jnp.asarray(self.x0.pos_w).dtype


def _is_number(x):
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def read_waypoints(path: str):
    """(times, points) lists from a waypoint JSON file, checked: a ValueError names the file and
    the key or the row that is wrong."""
    try:
        with open(path) as fh:
            d = json.load(fh)
    except OSError as e:
        raise ValueError(f"{path}: cannot read it ({e.strerror or e})") from None
    except ValueError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    form = 'an object {"times": [t0, t1, ...], "points": [[x, y, z], ...]}'
    if not isinstance(d, dict):
        raise ValueError(f"{path}: must hold {form}, got a JSON {type(d).__name__}")
    missing = [k for k in ("times", "points") if k not in d]
    unknown = sorted(set(d) - {"times", "points"})
    if missing or unknown:
        raise ValueError(f"{path}: must hold {form}; " + "; ".join(
            ([f"missing {', '.join(missing)}"] if missing else []) + ([f"unknown {', '.join(unknown)}"] if unknown
                                                                      else [])))
    times, points = d["times"], d["points"]
    if not isinstance(times, list) or not all(_is_number(t) for t in times):
        bad = next((i for i, t in enumerate(times) if not _is_number(t)), None) if isinstance(times, list) else None
        raise ValueError(f"{path}: times must be a list of numbers"
                         + (f"; times[{bad}] is {times[bad]!r}" if bad is not None else ""))
    if not isinstance(points, list):
        raise ValueError(f"{path}: points must be a list of rows [x, y, z], got a JSON {type(points).__name__}")
    for i, row in enumerate(points):
        if not (isinstance(row, list) and len(row) == 3 and all(_is_number(c) for c in row)):
            raise ValueError(f"{path}: points[{i}] must be a row of 3 numbers [x, y, z], got {row!r}")
    if len(points) != len(times):
        raise ValueError(f"{path}: {len(times)} times but {len(points)} points; give one point per time")
    return times, points


def stack(items):
    """Stack pytrees (scenarios, gains) along a new leading sample axis."""
    items = list(items)
    if not items:
        raise ValueError("stack([]): give at least one scenario (or gains set) to stack")
    t0 = jax.tree_util.tree_structure(items[0])
    for i, it in enumerate(items[1:], 1):
        if jax.tree_util.tree_structure(it) != t0:
            raise ValueError(f"stack: item {i} has another structure than item 0 (a different reference kind or "
                             "function, controller gains class, or turbulence size?); every item must match")
    return jax.tree_util.tree_map(_stack_leaf, *items)


def _stack_leaf(*xs):
    """One leaf's values stacked on the host (``np.stack``, then one transfer), linear in their
    number; ``jnp.stack`` of n device arrays traces an n-operand concatenation whose compile time
    grows faster than n (4,096 scenarios took 76-99 s). Typed PRNG keys stay on ``jnp.stack``."""
    if any(isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) for x in xs):
        return jnp.stack(xs)
    return jnp.asarray(np.stack([np.asarray(x) for x in xs]), dtype=jnp.result_type(xs[0]))


def batch_size(tree) -> int:
    """Size of the leading axis shared by every leaf; ValueError if they disagree."""
    sizes = {int(np.shape(l)[0]) if np.ndim(l) else None for l in jax.tree_util.tree_leaves(tree)}
    if None in sizes or len(sizes) != 1:
        raise ValueError(
            f"every leaf must have the same leading sample axis, got sizes {sorted(s for s in sizes if s is not None)}"
            + (" and scalars" if None in sizes else "")
        )
    return sizes.pop()


def index(tree, i):
    """The i-th sample of a batched pytree."""
    return jax.tree_util.tree_map(lambda l: l[i], tree)


@functools.partial(jax.jit, static_argnums=1)
def first_rows(tree, n: int):
    """The first ``n`` samples of every leaf of a batched pytree, as one compiled program per
    (structure, shapes, n): a slice per leaf run op by op would compile a small program for each
    leaf shape instead."""
    return jax.tree_util.tree_map(lambda l: l[:n], tree)


@functools.partial(jax.jit, static_argnums=1)
def pad_rows(tree, n: int):
    """Every leaf of a batched pytree extended to ``n`` samples with copies of its last one (one
    compiled program per structure, shapes and n)."""
    def pad(l):
        extra = n - l.shape[0]
        return l if extra == 0 else jnp.concatenate([l, jnp.repeat(l[-1:], extra, 0)], 0)

    return jax.tree_util.tree_map(pad, tree)
