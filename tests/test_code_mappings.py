"""The suite's guard against the kernel's mapping limit (``conftest._bounded_code_mappings``) rests on this:
XLA's CPU backend maps compiled kernels' code per kernel, and dropping the compiled programs unmaps it."""

import jax
import jax.numpy as jnp
import pytest

from conftest import _mappings


@pytest.mark.skipif(_mappings() == 0, reason="no /proc/self/maps")
def test_dropping_compiled_programs_unmaps_their_code():
    def many_kernels(x):  # each sort is a kernel of its own
        return [jnp.sort(x * (i + 1) + i) for i in range(60)]

    counts = []
    for _ in range(3):  # the first round also maps what JAX keeps for good (thread stacks, arenas)
        jax.clear_caches()
        before = _mappings()
        jax.block_until_ready(jax.jit(many_kernels)(jnp.arange(64.0)))
        grown = _mappings()
        jax.clear_caches()
        counts.append((before, grown, _mappings()))
    for before, grown, after in counts[1:]:
        assert grown - before >= 60, counts  # at least a mapping per kernel
        assert after - before <= (grown - before) // 10, counts  # and they go with the program
