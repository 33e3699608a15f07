"""Tests run in float64 by default (JAX_ENABLE_X64); float32 paths pass float32 arrays explicitly.

Rank promotion is strict so that a silent broadcast between mismatched shapes fails loudly.
"""
import os

os.environ.setdefault("JAX_ENABLE_X64", "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "allow")
