"""``--compile-report FILE``: where each test's seconds go, to keep the suite fast.

Per test (setup, call and teardown together) it records the wall seconds, and the seconds JAX
spent tracing, lowering and compiling in the test's own process, with the programs compiled
(name and seconds, largest first). Compilation in a subprocess the test starts is in its wall
time only. Under pytest-xdist each worker writes ``FILE.<worker>``; the controller merges them
into FILE, tests sorted by wall time. Read it with ``python -m json.tool FILE | less``.
"""
from __future__ import annotations

import glob
import json
import logging
import os
import re
import time

import pytest

_FINISHED = re.compile(r"Finished (tracing|jaxpr to MLIR module conversion|XLA compilation)"
                       r"(?: of)? (.*?) in ([0-9.eE+-]+) sec")
_KIND = {"tracing": "trace_s", "jaxpr to MLIR module conversion": "lower_s", "XLA compilation": "compile_s"}


class _Recorder(logging.Handler):
    def __init__(self):
        super().__init__(logging.WARNING)
        self.current = None

    def emit(self, record):
        if self.current is None:
            return
        m = _FINISHED.search(record.getMessage())
        if m is None:
            return
        kind, name, secs = _KIND[m.group(1)], m.group(2), float(m.group(3))
        self.current[kind] += secs
        if kind == "compile_s":
            self.current["programs"].append((name, round(secs, 3)))


def pytest_addoption(parser):
    parser.addoption("--compile-report", metavar="FILE", default=None,
                     help="write each test's wall, trace, lowering and compile seconds to FILE (JSON)")


def pytest_configure(config):
    path = config.getoption("--compile-report")
    if not path:
        return
    import jax  # noqa: PLC0415  (only when the report is asked for)

    jax.config.update("jax_log_compiles", True)
    rec = _Recorder()
    # JAX logs each finished trace, lowering and compilation at WARNING once jax_log_compiles is on;
    # they are kept here and not shown.
    for name in ("jax._src.dispatch", "jax._src.interpreters.pxla", "jax._src.compiler"):
        lg = logging.getLogger(name)
        lg.addHandler(rec)
        lg.propagate = False
    config._compile_report = dict(path=path, recorder=rec, tests={})


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    state = getattr(item.config, "_compile_report", None)
    if state is None:
        yield
        return
    entry = dict(wall_s=0.0, trace_s=0.0, lower_s=0.0, compile_s=0.0, programs=[])
    state["recorder"].current = entry
    t = time.perf_counter()
    yield
    entry["wall_s"] = time.perf_counter() - t
    state["recorder"].current = None
    entry["programs"].sort(key=lambda p: -p[1])
    entry["programs"] = entry["programs"][:12]
    for k in ("wall_s", "trace_s", "lower_s", "compile_s"):
        entry[k] = round(entry[k], 2)
    state["tests"][item.nodeid] = entry


def pytest_unconfigure(config):
    state = getattr(config, "_compile_report", None)
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if state is None:
        return
    if worker:
        with open(f"{state['path']}.{worker}", "w") as fh:
            json.dump(state["tests"], fh)
        return
    tests = dict(state["tests"])
    for part in glob.glob(f"{glob.escape(state['path'])}.gw*"):
        with open(part) as fh:
            tests.update(json.load(fh))
        os.remove(part)
    order = sorted(tests.items(), key=lambda kv: -kv[1]["wall_s"])
    total = {k: round(sum(v[k] for _, v in order), 1) for k in ("wall_s", "trace_s", "lower_s", "compile_s")}
    with open(state["path"], "w") as fh:
        json.dump(dict(total=total, tests=dict(order)), fh, indent=1)
