"""The batch: ``vmap`` over samples in micro-batches (``lax.map`` over groups), sharded over
devices along the sample axis (``jax.sharding``, ``shard_map``), on one host or many."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from . import trace_cache
from .closed_loop import rollout_impl
from .memory import check_log_memory
from .scenarios import Scenario, batch_size, first_rows, pad_rows
from .soa import soa_vmap
from .types import Log, SimConfig, is_concrete
from .validation import canonical, resolved, validate_config, validate_gains

__all__ = ["rollout_batch", "lower_rollout_batch", "sample_mesh", "shard_samples", "resolve_micro_batch", "in_groups",
           "MICRO_BATCH_SIZES", "SMALL_MICRO_BATCH_SIZES", "DEFAULT_MICRO_BATCH", "ENGINES", "DEFAULT_ENGINE"]

ENGINES = ("fused", "vmap")
DEFAULT_ENGINE = "fused"


def vmap_engine(engine: str):
    """The batching transformation of ``engine``: ``"fused"`` is ``ftcjax.soa.soa_vmap`` (the
    per-sample program evaluated component by component, the same results to round-off in
    fewer, vectorised kernels), ``"vmap"`` is ``jax.vmap`` (the reference)."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    return soa_vmap if engine == "fused" else jax.vmap


def in_groups(f, group: int, *trees):
    """``f(*trees)`` for trees batched on their leading axis, computed ``group`` samples at a time
    (``lax.map`` over consecutive groups, one after another) and joined again on the leading axis:
    each sample's result as one call would give it, up to round-off. The batch must divide into
    groups (the callers choose ``group`` so)."""
    n = jax.tree_util.tree_leaves(trees[0])[0].shape[0]
    split = lambda x: x.reshape((n // group, group) + x.shape[1:])  # noqa: E731
    out = jax.lax.map(lambda ts: f(*ts), tuple(jax.tree_util.tree_map(split, t) for t in trees))
    return jax.tree_util.tree_map(lambda x: x.reshape((n,) + x.shape[2:]), out)


def _batch_local(cfg, gains, scenarios, gains_batched, micro_batch, engine=DEFAULT_ENGINE):
    """vmap over samples (``vmap_engine(engine)``), in groups of ``micro_batch`` (``in_groups``)."""
    in_axes = (0 if gains_batched else None, 0)
    f = vmap_engine(engine)(functools.partial(rollout_impl, cfg), in_axes=in_axes)
    if not micro_batch:
        return f(gains, scenarios)
    if gains_batched:
        return in_groups(f, micro_batch, gains, scenarios)
    return in_groups(lambda s: f(gains, s), micro_batch, scenarios)


def _mesh_token(cfg, gains_batched, micro_batch, mesh, engine=DEFAULT_ENGINE):
    """The static arguments with the mesh as what the program reads of it (a mesh holds devices,
    which do not pickle): its axis names and device ids."""
    m = None if mesh is None else (tuple(mesh.axis_names), tuple(int(d.id) for d in mesh.devices.flat))
    return cfg, gains_batched, micro_batch, m, engine


@functools.partial(trace_cache.program, static_argnums=(0, 3, 4, 5, 6), key=_mesh_token)
def _rollout_batch_jit(cfg, gains, scenarios, gains_batched, micro_batch, mesh, engine=DEFAULT_ENGINE):
    local = functools.partial(_batch_local, cfg, gains_batched=gains_batched, micro_batch=micro_batch,
                              engine=engine)
    if mesh is None:
        return local(gains, scenarios)
    spec = PartitionSpec("samples")
    sharded = jax.shard_map(local, mesh=mesh, in_specs=(spec if gains_batched else PartitionSpec(), spec),
                            out_specs=spec, check_vma=False)
    return sharded(gains, scenarios)


def sample_mesh(devices=None) -> Mesh:
    """A 1-D mesh named ``"samples"`` over all (or the given) devices, every host included."""
    devs = np.asarray(jax.devices() if devices is None else devices)
    return Mesh(devs, ("samples",))


def shard_samples(tree, mesh: Mesh | None = None):
    """Place a batched pytree with its leading axis split over the mesh.

    Works on one host and on many (``jax.distributed.initialize()``): every process passes the
    same full batch (e.g. drawn from the same seed) and keeps only its devices' slices. The
    leading axis must be a multiple of the device count.
    """
    mesh = sample_mesh() if mesh is None else mesh

    def put(x):
        x = np.asarray(x)
        sh = NamedSharding(mesh, PartitionSpec("samples", *([None] * (x.ndim - 1))))
        return jax.make_array_from_callback(x.shape, sh, lambda idx: x[idx])

    return jax.tree_util.tree_map(put, tree)


def _to_host(tree):
    if jax.process_count() > 1:
        return multihost_utils.process_allgather(tree, tiled=True)
    return tree


DEFAULT_MICRO_BATCH = "auto"
MICRO_BATCH_SIZES = (512, 256, 128, 64)   # "auto" on a CPU: the largest that pads by <= 1/8
SMALL_MICRO_BATCH_SIZES = (8, 16, 32)     # "auto" on a CPU for fewer than 64 samples per device
_AUTO_MAX_PADDING = 0.125


def resolve_micro_batch(micro_batch, batch: int, devices: int, platform: str | None = None) -> int:
    """The vectorised group size ``rollout_batch`` uses for ``batch`` samples on ``devices``
    devices (0 = one vmap over each device's whole share).

    An int is returned as given (checked); ``None`` means 0. ``"auto"``: 0 on an accelerator
    (one vmap keeps a GPU busy; groups run one after another); on a CPU the largest of
    ``MICRO_BATCH_SIZES`` whose padding of the batch (to a multiple of size x devices) adds at
    most 1/8 of it, else 64, or for a batch of fewer than 64 samples per device the smallest of
    8, 16, 32 that holds its share in one group (so 64 flights on 2 devices run as 2 x 32, not
    as 2 x 64 with half of them padding; batches of up to 8 per device share one program). Larger
    groups amortise XLA's per-kernel cost (~170 kernels per step): on 2 CPU devices, B = 4096,
    groups of 512 ran ~1.4x faster than groups of 64 (docs/performance.md)."""
    if micro_batch is None:
        return 0
    if isinstance(micro_batch, str):
        if micro_batch != "auto":
            raise ValueError(f"micro_batch must be an int >= 0, None or 'auto', got {micro_batch!r}")
        platform = jax.devices()[0].platform if platform is None else platform
        if platform != "cpu":
            return 0
        for size in MICRO_BATCH_SIZES:
            unit = size * devices
            padded = -(-batch // unit) * unit
            if padded - batch <= _AUTO_MAX_PADDING * batch:
                return size
        share = -(-batch // devices)
        return next((s for s in SMALL_MICRO_BATCH_SIZES if share <= s), MICRO_BATCH_SIZES[-1])
    if isinstance(micro_batch, bool) or not (isinstance(micro_batch, int) and micro_batch >= 0):
        raise ValueError(f"micro_batch must be an int >= 0, None or 'auto', got {micro_batch!r}")
    return int(micro_batch)


def rollout_batch(cfg: SimConfig, gains, scenarios: Scenario, *, gains_batched: bool = False,
                  shard: bool = True, micro_batch: int | str | None = DEFAULT_MICRO_BATCH,
                  engine: str = DEFAULT_ENGINE) -> Log:
    """Simulate a batch of scenarios (leading sample axis on every leaf), vectorised over samples.

    Args:
      cfg: static SimConfig.
      gains: one gain set shared by every sample, or (``gains_batched=True``) one per sample.
      scenarios: a batched Scenario (``ftcjax.stack``).
      shard: split the sample axis over all devices when there are several.
      micro_batch: samples are simulated in vectorised groups of this size (``lax.map`` over
        groups on each device). With an int, a sample's result depends only on its own inputs
        and its position modulo ``micro_batch``, never on the batch size or the device count:
        the same inputs give bitwise-identical results sharded or not, in one chunk or many.
        (XLA's CPU vectorisation otherwise changes round-off with the batch layout, and the
        paper's sliding-mode observers amplify round-off.) ``0`` or ``None``: one vmap over the
        whole per-device batch (reproducible only to round-off). ``"auto"`` (default): the
        size ``resolve_micro_batch`` picks from the batch size, device count and platform
        (groups of up to 512 on a CPU, one vmap on an accelerator); results are then bitwise
        reproducible for the same batch size and devices; pass an int to make them independent
        of those too.
      engine: ``"fused"`` (default): the per-sample closed loop evaluated component by
        component (``ftcjax.soa``: every 3- and 4-vector as separate contiguous arrays), ~1.5-2.5x
        faster on a CPU; ``"vmap"``: ``jax.vmap`` of the same per-sample code, the reference.
        The two agree to round-off (tests/test_soa.py); derivatives through either are exact.
      The batch is padded (with copies of its last sample) to a multiple of
      ``micro_batch x devices`` and trimmed afterwards.
    Returns:
      Log with every field of shape (B, n_log, ...).
    """
    validate_config(cfg)
    vmap_engine(engine)
    cfg = resolved(cfg)
    if gains_batched:
        try:
            batch_size(gains)
        except ValueError:
            raise ValueError("gains_batched=True needs one gain set per sample: a leading sample axis on every "
                             "gains leaf (ftcjax.stack([gains, ...])); for one gain set shared by every "
                             "sample, pass gains_batched=False") from None
    validate_gains(cfg, gains, 1 if gains_batched else 0)
    scenarios.validate(1)
    gains, scenarios = canonical(gains, scenarios)
    B = batch_size(scenarios)
    if gains_batched and batch_size(gains) != B:
        raise ValueError(f"gains has {batch_size(gains)} samples but scenarios has {B}")
    n_dev = jax.device_count() if shard else 1
    micro_batch = resolve_micro_batch(micro_batch, B, n_dev)
    unit = n_dev * (micro_batch or 1)
    Bp = -(-B // unit) * unit
    if Bp != B:
        scenarios = pad_rows(scenarios, Bp)
        gains = pad_rows(gains, Bp) if gains_batched else gains
    # The same per-device program runs on one device or many (shard_map over a 1-device mesh
    # too), so that results do not depend on the device count.
    # Without micro-batching on one device: a plain vmap, which also lets jit partition the batch
    # by the sharding its inputs already carry (e.g. inside a user's jitted gradient).
    mesh = sample_mesh(jax.devices()[:n_dev]) if (micro_batch or n_dev > 1) else None
    # Inside a user's jit or grad (traced inputs) the shard_map alone splits the batch; the
    # placement of concrete inputs and the gather of the outputs happen only outside.
    traced = any(not is_concrete(l) for l in jax.tree_util.tree_leaves((gains, scenarios)))
    if not traced:                  # refuse a log that cannot fit before anything is allocated
        check_log_memory(cfg, gains, scenarios, Bp, gains_batched)
    if n_dev > 1 and not traced:
        scenarios = shard_samples(scenarios, mesh)
        gains = shard_samples(gains, mesh) if gains_batched else gains
    out = _rollout_batch_jit(cfg, gains, scenarios, gains_batched, micro_batch or 0, mesh, engine)
    if n_dev > 1 and not traced:
        out = _to_host(out)
        if Bp != B:
            # Trim the padding on the host, shard by shard: slicing the sharded arrays would be a
            # second multi-device program (an all-gather), and XLA's CPU collectives can deadlock
            # when the host's threads are oversubscribed (seen: a sweep hung at 0 % CPU).
            return jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a)[:B]), out)
    return first_rows(out, B) if Bp != B else out


def lower_rollout_batch(cfg: SimConfig, gains, scenarios: Scenario, micro_batch: int = 0, devices=None,
                        engine: str = DEFAULT_ENGINE):
    """The batched rollout lowered (``jax.stages.Lowered``) exactly as ``rollout_batch`` runs it on
    ``devices`` (default: the first device) with groups of ``micro_batch``; ``.compile().as_text()``
    is the program the kernel census reads (experiments.fusion_census). The batch must be a
    multiple of ``micro_batch`` x the device count (no padding here)."""
    validate_config(cfg)
    cfg = resolved(cfg)
    validate_gains(cfg, gains, 0)
    vmap_engine(engine)
    gains, scenarios = canonical(gains, scenarios)
    devs = jax.devices()[:1] if devices is None else list(devices)
    mesh = sample_mesh(devs) if (micro_batch or len(devs) > 1) else None
    return _rollout_batch_jit.lower(cfg, gains, scenarios, False, int(micro_batch), mesh, engine)
