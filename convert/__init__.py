"""Torch VGGT checkpoints -> httm_jax checkpoint folders (`httm-vggt-convert`, see convert.cli)."""

from httm_jax.weights.convert import (CheckReport, ConfigError, SourceError, Summary, check_checkpoint, convert_checkpoint,
                          load_config)

__all__ = ["CheckReport", "ConfigError", "SourceError", "Summary", "check_checkpoint", "convert_checkpoint",
           "load_config"]
