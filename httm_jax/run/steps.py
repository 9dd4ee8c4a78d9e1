"""The progress of a run in steps (run.forward.StagedForward, run.offload.OffloadedSteps): one reporter that
counts the steps and hands each to the caller's on_step(stage, done, total)."""

from __future__ import annotations

from typing import Callable, Optional


def step_reporter(on_step: Optional[Callable[[str, int, int], None]], total: int) -> Callable[[str], None]:
    """step(stage) after each of a staged run's `total` steps -> on_step(stage, done, total) (None: nothing)."""
    done = 0

    def step(stage: str) -> None:
        nonlocal done
        done += 1
        if on_step is not None:
            on_step(stage, done, total)

    return step
