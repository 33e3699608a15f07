"""ftcjax.tracing: the collector's young-generation threshold is raised while the library traces,
and the process's own thresholds come back afterwards, whatever the nesting and the threads."""

import gc
import threading

import jax.numpy as jnp
import pytest

from ftcjax import trace_cache, tracing


@pytest.fixture
def default_thresholds():
    before = gc.get_threshold()
    gc.set_threshold(700, 10, 10)
    yield
    gc.set_threshold(*before)


def test_raised_inside_restored_after_and_nested(default_thresholds):
    with tracing.fewer_collections():
        assert gc.get_threshold() == (tracing.GEN0, 10, 10)
        with tracing.fewer_collections():
            assert gc.get_threshold()[0] == tracing.GEN0
        assert gc.get_threshold()[0] == tracing.GEN0        # the inner exit leaves the outer's setting
    assert gc.get_threshold() == (700, 10, 10)


def test_restored_after_an_error(default_thresholds):
    with pytest.raises(RuntimeError), tracing.fewer_collections():
        raise RuntimeError("boom")
    assert gc.get_threshold() == (700, 10, 10)


def test_the_programs_own_settings_are_left_alone(default_thresholds):
    # a threshold set by the program while inside is kept on exit
    with tracing.fewer_collections():
        gc.set_threshold(5000, 20, 20)
    assert gc.get_threshold() == (5000, 20, 20)
    # a higher threshold, or a collector turned off by threshold 0, is not touched
    for t in ((500_000, 10, 10), (0, 10, 10)):
        gc.set_threshold(*t)
        with tracing.fewer_collections():
            assert gc.get_threshold() == t
        assert gc.get_threshold() == t


def test_overlapping_threads_keep_it_raised_until_the_last_leaves(default_thresholds):
    inside, release = threading.Event(), threading.Event()

    def other():
        with tracing.fewer_collections():
            inside.set()
            release.wait(10)

    t = threading.Thread(target=other)
    with tracing.fewer_collections():
        t.start()
        assert inside.wait(10)
    assert gc.get_threshold()[0] == tracing.GEN0          # the other thread is still inside
    release.set()
    t.join(10)
    assert gc.get_threshold() == (700, 10, 10)


def test_a_program_traces_inside_it(default_thresholds):
    seen = []

    def f(x):
        seen.append(gc.get_threshold()[0])                 # runs while JAX traces f
        return x * 2.0

    prog = trace_cache.Program(f, name="tests.test_tracing.f")
    assert float(prog(jnp.asarray(1.5))) == 3.0
    assert seen == [tracing.GEN0]
    assert gc.get_threshold() == (700, 10, 10)
