"""The one rule for running N items `chunk` at a time: step i covers [start, start + chunk) with
start = min(i * chunk, N - chunk), so the ragged last step overlaps the previous one instead of being padded.
A per-item computation writes identical values on the overlap, so nothing is padded and nothing sliced off.
Used by the MLP's token chunks (models.layers), the DPT heads' frame chunks (models.dpt_head) and the staged
forward pass (run.forward, run.offload)."""

from __future__ import annotations

from typing import Any


def num_chunks(n: int, chunk: int) -> int:
    """Steps that cover n items `chunk` at a time (chunk <= n)."""
    return -(-n // chunk)


def chunk_start(i: Any, n: int, chunk: int) -> Any:
    """The first item of step i: min(i * chunk, n - chunk); i a Python int or a traced integer."""
    if isinstance(i, int):
        return min(i * chunk, n - chunk)
    import jax.numpy as jnp

    return jnp.minimum(i * chunk, n - chunk)


def chunk_starts(n: int, chunk: int) -> list[int]:
    """[chunk_start(i, n, chunk) for every step]."""
    return [chunk_start(i, n, chunk) for i in range(num_chunks(n, chunk))]


def chunk_new(starts: list[int], k: int, chunk: int) -> int:
    """The first row of step k's output not already covered by step k - 1 (nonzero only for the ragged last
    step, which overlaps the one before it): concatenating out_k[lo:] over the steps gives the n items once."""
    return 0 if k == 0 else starts[k - 1] + chunk - starts[k]
