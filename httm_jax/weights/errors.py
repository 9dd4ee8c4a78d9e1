"""The errors of loading weights, each naming the file or folder and the fix."""

from __future__ import annotations


class CheckpointError(ValueError):
    """A checkpoint folder that cannot be loaded (missing parts, corrupt data, or a tree that does not fit
    its config); the message names the folder and the fix."""


class CorruptCheckpointError(CheckpointError):
    """A checkpoint whose stored data is damaged (checksums fail, chunks unreadable, manifest unparsable):
    re-converting the source fixes it (httm_jax.weights.hub does so for its cache)."""


class ConfigError(ValueError):
    """A config file that cannot be read as a VGGT config; names the file."""
