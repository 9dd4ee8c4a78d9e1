"""What the runs in steps (run.forward.StagedForward, run.offload.OffloadedSteps) share: the DPT heads they run
chunk by chunk, the stitching of those chunks, and one reporter that counts the steps and hands each to the
caller's on_step(stage, done, total)."""

from __future__ import annotations

from typing import Any, Callable, Optional, Sequence

from httm_jax.utils.chunks import chunk_new


def step_reporter(on_step: Optional[Callable[[str, int, int], None]], total: int) -> Callable[[str], None]:
    """step(stage) after each of a staged run's `total` steps -> on_step(stage, done, total) (None: nothing)."""
    done = 0

    def step(stage: str) -> None:
        nonlocal done
        done += 1
        if on_step is not None:
            on_step(stage, done, total)

    return step


def dpt_heads(config) -> list[tuple[str, Any, Any, tuple[str, str]]]:
    """The DPT heads VGGTConfig `config` enables, as a staged run calls them: (params name, VGGT method, head
    config, its two output keys)."""
    from httm_jax.models.vggt import VGGT

    heads = [("depth_head", config.enable_depth, VGGT.depth, config.depth_head_config, ("depth", "depth_conf")),
             ("point_head", config.enable_point, VGGT.points, config.point_head_config,
              ("world_points", "world_points_conf"))]
    return [(name, method, head_config(), keys) for name, on, method, head_config, keys in heads if on]


def stitch_chunks(run_chunk: Callable[[int], Sequence[Any]], starts: list[int], chunk: int,
                  concatenate: Callable, on_chunk: Callable[[int], None]) -> list[Any]:
    """run_chunk(start) for every chunk start (utils.chunks) -> its outputs [1, chunk, ...] each, joined along
    the frame axis with the ragged last chunk's overlap left out (chunk_new): [1, S, ...] each. on_chunk(k)
    after chunk k."""
    parts = []
    for k, a in enumerate(starts):
        lo = chunk_new(starts, k, chunk)
        parts.append([r[:, lo:] for r in run_chunk(a)])
        on_chunk(k)
    return [concatenate([pt[j] for pt in parts], axis=1) for j in range(len(parts[0]))]
