"""Readers and writers: the reconstruction folder (export.py), what other tools consume (COLMAP sparse models
with optional bundle adjustment, nerfstudio transforms.json, GLB scenes, the HTML viewer) and video.

Each module imports only numpy (and the standard library) at import time; an optional dependency is imported
where it is used, through `require`, so a missing extra is one line naming the pip command.
"""

from __future__ import annotations

import importlib
from types import ModuleType


class MissingExtraError(ImportError):
    """An optional dependency is not installed; the message names the pip command that installs it."""


def require(module: str, extra: str, feature: str, pip_name: str | None = None) -> ModuleType:
    """Import `module` or raise MissingExtraError naming `pip install 'httm-jax[extra]'`."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingExtraError(f"{feature} needs the '{module}' package: pip install 'httm-jax[{extra}]' "
                                f"(or: pip install {pip_name or module})") from None
