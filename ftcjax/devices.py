"""Devices for the batch axis: one XLA device per CPU core, and patient CPU collectives.

On a CPU, XLA runs a closed-loop program on one core per device, so the sample axis is split
over several host devices to use every core (``XLA_FLAGS=--xla_force_host_platform_device_count``).
``use_all_cores()`` sets that up before JAX starts, unless the user already chose (the flag is
set, or ``JAX_PLATFORMS`` names an accelerator), and turns on the persistent compilation cache
(``ftcjax.compile_cache``). The command-line tools call it first.

``import ftcjax`` sets the other flags this project relies on (multi-output fusion, patient CPU
collectives), before JAX's backend starts and never after: every process that imports ftcjax,
a command or a user's script, then compiles under the same ``XLA_FLAGS``, which JAX's
persistent compilation cache hashes into its keys (the device count excepted), so a program
one of them compiled is found by the others.
"""

from __future__ import annotations

import os
from importlib.metadata import version

import jax

from .compile_cache import enable as compile_cache_enable

__all__ = ["use_all_cores", "patient_cpu_collectives", "multi_output_fusion", "device_summary", "init_multihost",
           "CPU_COLLECTIVE_FLAGS", "MULTI_OUTPUT_FUSION_FLAG", "ENV_NO_FUSION_FLAG"]

CPU_COLLECTIVE_FLAGS = ("--xla_cpu_collective_timeout_seconds=86400",
                        "--xla_cpu_collective_call_terminate_timeout_seconds=86400")


def _backend_started():
    """Whether JAX has started a backend (then the device count can no longer change): every
    start goes through the public ``jax.extend.backend.get_backend``, whose results are cached;
    an empty cache means none has started. Without that cache (another JAX), assume not."""
    try:
        from jax.extend import backend  # noqa: PLC0415  (inside the try: an API another JAX may lack)
        return backend.get_backend.cache_info().currsize > 0
    except Exception:  # noqa: BLE001  (no such API in this JAX: assume not started)
        return False


# The jaxlib that introduced these flags (and the timeouts they lift); an older XLA aborts at start
# on a flag it does not know (checked in the wheels: absent in 0.8.1, present from 0.8.2).
_COLLECTIVE_FLAGS_SINCE = (0, 8, 2)


def _jaxlib_version() -> tuple:
    """The installed jaxlib's (major, minor, patch), read without starting JAX; () if unknown."""
    try:
        parts = []
        for p in version("jaxlib").split(".")[:3]:
            digits = "".join(ch for ch in p if ch.isdigit())
            parts.append(int(digits or 0))
        return tuple(parts)
    except Exception:
        return ()


MULTI_OUTPUT_FUSION_FLAG = "--xla_backend_extra_options=xla_cpu_use_multi_output_fusion"
ENV_NO_FUSION_FLAG = "FTCJAX_NO_FUSION_FLAG"


def multi_output_fusion() -> bool:
    """Turn on the XLA CPU backend's multi-output fusion before the backend starts
    (``MULTI_OUTPUT_FUSION_FLAG`` appended to ``XLA_FLAGS``); ``import ftcjax`` calls it.

    With it, one kernel may write several of a step's values, so XLA stops recomputing the cheap
    operations that several kernels read: measured on this project's closed loop (2-core CPU,
    float32, B = 1024, 500 steps; docs/performance.md, "The fused step"), the gradient ran ~3x
    faster and compiled ~2x faster, the component-major forward pass ~1.5x faster. It is
    ignored on accelerators. Left alone when the backend has already started (the flag can no
    longer act), when ``XLA_FLAGS`` already sets ``xla_backend_extra_options`` (the user
    chose), or with ``FTCJAX_NO_FUSION_FLAG=1`` (which also removes the flag from an inherited
    ``XLA_FLAGS``). Returns whether the flag is now in XLA_FLAGS."""
    flags = os.environ.get("XLA_FLAGS", "")
    if _backend_started():
        return MULTI_OUTPUT_FUSION_FLAG in flags
    if os.environ.get(ENV_NO_FUSION_FLAG, "") not in ("", "0"):
        # also drop the flag a parent process of this project passed down in XLA_FLAGS
        os.environ["XLA_FLAGS"] = " ".join(f for f in flags.split() if f != MULTI_OUTPUT_FUSION_FLAG)
        return False
    if MULTI_OUTPUT_FUSION_FLAG in flags:
        return True
    if "xla_backend_extra_options" in flags:
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {MULTI_OUTPUT_FUSION_FLAG}".strip()
    return True


def patient_cpu_collectives():
    """Lift XLA's CPU collective timeouts (40 s by default) before the backend starts;
    ``import ftcjax`` calls it.

    With several host devices on few cores, one device's thread can reach a cross-device
    collective long after the other (it was descheduled, or its chunk is long); XLA then aborts
    the process ("Termination timeout for all gather"). A flag already in XLA_FLAGS is kept.
    With a jaxlib older than 0.8.2 (no such flags, no such timeouts) nothing is set. Once the
    backend has started, XLA_FLAGS is left alone: the flags could no longer act, and JAX's
    persistent compilation cache hashes XLA_FLAGS into every key, so a change then would only
    make the process's later programs miss the entries that every other process finds (a
    command run in a process that had compiled before, as tests do)."""
    v = _jaxlib_version()
    if (v and v < _COLLECTIVE_FLAGS_SINCE) or _backend_started():
        return
    flags = os.environ.get("XLA_FLAGS", "")
    for f in CPU_COLLECTIVE_FLAGS:
        if f.split("=")[0] not in flags:
            flags = f"{flags} {f}".strip()
    os.environ["XLA_FLAGS"] = flags


def use_all_cores(n: int | None = None, compile_cache: bool = True) -> int | None:
    """Split the host CPU into ``n`` XLA devices (default: one per core) before JAX starts, lift
    the CPU collective timeouts and, with ``compile_cache``, keep compiled programs between runs
    (``ftcjax.compile_cache.enable``: off by ``FTCJAX_NO_CACHE=1``, moved by ``FTCJAX_CACHE_DIR``).
    The device count is left alone if the user already set
    ``--xla_force_host_platform_device_count``, if ``JAX_PLATFORMS`` names something other than
    the CPU, or if JAX's backend has already started (then the device count can no longer
    change). Returns the count it set, or None."""
    patient_cpu_collectives()
    multi_output_fusion()
    if compile_cache:
        compile_cache_enable()
    flags = os.environ.get("XLA_FLAGS", "")
    platforms = os.environ.get("JAX_PLATFORMS", "")
    if "xla_force_host_platform_device_count" in flags or _backend_started():
        return None
    if platforms and platforms.strip().lower() not in ("cpu",):
        return None
    n = n if n is not None else (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count())
    n = max(1, int(n or 1))
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()
    return n


def device_summary() -> dict:
    """What the results ran on: platform, device count, process count (for every output JSON)."""
    return dict(platform=jax.devices()[0].platform, devices=jax.device_count(), local_devices=jax.local_device_count(),
                processes=jax.process_count(), device_kind=jax.devices()[0].device_kind)


def init_multihost(coordinator: str, num_processes: int, process_id: int):
    """Join a multi-process run (``jax.distributed.initialize``): ``coordinator`` is
    ``HOST:PORT`` of process 0, every process passes the same count and its own id (0 ..
    num_processes - 1). On CPUs the cross-process collectives use gloo. Every process then runs
    the same sweep on the same full batch (``simulate.shard_samples`` keeps each one's slices;
    results are gathered to every process)."""
    if not (isinstance(num_processes, int) and num_processes >= 1 and isinstance(process_id, int)
            and 0 <= process_id < num_processes):
        raise ValueError(f"init_multihost: need 0 <= process_id < num_processes, got {process_id}, {num_processes}")
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"init_multihost: coordinator must be HOST:PORT, got {coordinator!r}")
    if os.environ.get("JAX_PLATFORMS", "cpu").strip().lower() in ("cpu", ""):
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)
