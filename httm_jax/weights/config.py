"""The one reader of VGGT configs: a VGGTConfig from whatever names one (a config.json in either form, a dict,
a VGGTConfig, or nothing: VGGT-1B).

Two forms of config.json exist, told apart by their keys: our own `VGGTConfig.to_dict()` (what a converted
checkpoint stores), and VGGT's constructor arguments (the official model's hub mixin writes them: img_size,
patch_size, embed_dim, enable_camera / enable_point / enable_depth / enable_track;
`VGGTConfig.from_reference_dict`).
"""

from __future__ import annotations

import json
import os
import pathlib
from typing import Any, Mapping

from httm_jax.weights.errors import ConfigError

CONFIG_FILE = "config.json"
# fields only our own form has: a dict holding any of them is VGGTConfig.to_dict()
_OWN_KEYS = ("dtype", "dpt_frames_chunk", "merge", "merge_layers", "kept_layers_dtype")
_FORMS = ("a VGGT config.json holds VGGT's init arguments (img_size, patch_size, embed_dim, enable_camera / "
          "enable_point / enable_depth / enable_track) or httm_jax's VGGTConfig.to_dict(); pass the architecture "
          "yourself: config=VGGTConfig(...) or a JSON path (httm-vggt-convert --config JSON)")


def config_from_dict(d: Any, where: Any):
    """VGGTConfig from a parsed config.json in either form. `where` names the file in the ConfigError raised
    for anything else (with its keys and the two forms)."""
    from httm_jax.models.vggt import VGGTConfig

    if not isinstance(d, dict):
        raise ConfigError(f"{where}: a JSON object of VGGTConfig fields was expected, got {type(d).__name__}")
    try:
        if any(k in d for k in _OWN_KEYS):
            return VGGTConfig.from_dict(d)
        return VGGTConfig.from_reference_dict(d)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: not a valid VGGT config: {e}\n  its keys: {sorted(d)}\n  {_FORMS}") from None


def read_json(path: str | os.PathLike, what: str = "config file") -> Any:
    """The parsed JSON of a config file; a ConfigError naming it when it is missing or not JSON."""
    p = pathlib.Path(path)
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such {what}") from None
    except IsADirectoryError:
        raise ConfigError(f"{p} is a folder, not a {what} (a JSON file)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{p}: not a JSON file ({e})") from None


def read_config(config: Any = None, *, where: str = "config", **overrides: Any):
    """A VGGTConfig from `config`: None (VGGT-1B), a VGGTConfig, a dict in either form, or the path of a
    config.json in either form; `overrides` then replace fields (e.g. enable_track=False). Raises ConfigError
    naming the file (or `where`) and the fix."""
    import dataclasses

    from httm_jax.models.vggt import VGGTConfig

    if config is None:
        out = VGGTConfig()
    elif isinstance(config, VGGTConfig):
        out = config
    elif isinstance(config, Mapping):
        out = config_from_dict(dict(config), where)
    elif isinstance(config, (str, os.PathLike)):
        out = config_from_dict(read_json(config), pathlib.Path(config))
    else:
        raise TypeError(f"{where} must be a VGGTConfig, a dict or a JSON path; got {type(config).__name__}")
    return dataclasses.replace(out, **overrides) if overrides else out
