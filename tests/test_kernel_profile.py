"""experiments.kernel_profile: kernel times attributed to the loop that launches them, on programs
whose structure is known."""

import jax
import jax.numpy as jnp
import pytest

from experiments.kernel_profile import hlo_index, kernel_times, loop_role, traced_events


def _two_loops():
    """A program with two sequential loops of known trip counts (7 and 3 iterations), each with a
    reduction, so that each body launches more than one kernel."""
    def f(x):
        a = jax.lax.fori_loop(0, 7, lambda i, v: jnp.sin(v) / (1.0 + jnp.sum(v * v)), x)
        return jax.lax.fori_loop(0, 3, lambda i, v: jnp.cos(v) * jnp.max(v), a * 2.0)
    x = jnp.linspace(0.0, 1.0, 4096)
    return jax.jit(f).lower(x).compile(), x


def test_every_kernel_is_timed_and_attributed_to_its_loop():
    compiled, x = _two_loops()
    jax.block_until_ready(compiled(x))
    out = kernel_times(traced_events(lambda: jax.block_until_ready(compiled(x))),
                       hlo_index(compiled.as_text()))
    # The shares are fractions of one total: they sum to 1 up to the rounding to 4 digits of each.
    assert sum(v["share"] for v in out["by_loop"].values()) == pytest.approx(1.0, abs=1e-3)
    assert out["complete"], out["by_loop"]
    # Each loop body's kernels ran once per iteration: the trip counts 7 and 3 are recovered
    # from the trace alone (nothing in the attribution knows them).
    runs = sorted(v["runs_per_kernel"][0] for k, v in out["by_loop"].items() if k != "outside any loop")
    assert runs == [3, 7], out["by_loop"]
    assert out["top_kernels"] and all(0 < k["share"] <= 1 for k in out["top_kernels"])


def test_a_trace_that_lost_events_is_flagged_and_an_empty_one_refused():
    txt = """HloModule m

body.1 {
  %p = f32[8]{0} parameter(0)
  %a.1 = f32[8]{0} fusion(%p), kind=kLoop, calls=%c1, metadata={op_name="jit(f)/while/body/sin"}
  ROOT %b.2 = f32[8]{0} fusion(%a.1), kind=kLoop, calls=%c2, metadata={op_name="jit(f)/while/body/mul"}
}

ENTRY main {
  %x = f32[8]{0} parameter(0)
  ROOT %while.3 = f32[8]{0} while(%x), condition=%cond, body=%body.1, metadata={op_name="jit(f)/while"}
}
"""
    idx = hlo_index(txt)
    assert idx["while_bodies"]["body.1"][0] == "while.3"
    ev = lambda n, d: {"ph": "X", "name": n, "dur": d}  # noqa: E731
    full = [ev("a.1", 1.0), ev("b.2", 3.0)] * 5 + [ev("while.3", 100.0)]
    out = kernel_times(full, idx)
    assert out["complete"] and out["kernel_us"] == 20.0          # the while's own event is not a kernel
    assert out["by_loop"]["while.3 (forward)"]["share"] == 1.0
    assert out["by_family"] == {"a": 0.25, "b": 0.75}
    assert not kernel_times(full[:-2], idx)["complete"]           # one kernel ran 5 times, the other 4
    with pytest.raises(ValueError, match="no kernel"):
        kernel_times([ev("while.3", 1.0)], idx)


def test_loop_roles_of_a_differentiated_rollout():
    remat = "jit(f)/vmap(transpose(jvp()))/while/body/checkpoint/rematted_computation/while"
    assert loop_role(remat) == "recomputation"
    assert loop_role("jit(f)/vmap(transpose(jvp()))/while/body/closed_call/checkpoint/while") == "reverse"
    assert loop_role("jit(f)/vmap(jvp())/while/body/closed_call/while") == "forward"
    # ftcjax.remat's explicit pullback: its recomputation and its reverse loop are named so
    assert loop_role("jit(f)/while/body/rematted_computation/while") == "recomputation"
    assert loop_role("jit(f)/while/body/reverse_pass/while") == "reverse"
