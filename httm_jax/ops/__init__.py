"""Pure-functional merging ops: HTTM, FastVGGT and dense attention behind one interface."""

from httm_jax.ops.config import FastVGGTConfig, HTTMConfig

__all__ = ["HTTMConfig", "FastVGGTConfig"]
