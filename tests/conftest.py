"""Test-wide JAX settings: CPU only, fp32 with highest matmul precision, a persistent compile cache.

These must be set before jax is imported anywhere, which is why they live at the top of conftest.
"""
import os
import pathlib

os.environ["JAX_PLATFORMS"] = "cpu"
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
_ROOT = pathlib.Path(__file__).resolve().parents[1]
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_ROOT / ".jax_cache"))

import jax  # noqa: E402

jax.config.update("jax_platforms", "cpu")
jax.config.update("jax_default_matmul_precision", "highest")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

import pytest  # noqa: E402

FIXTURES = pathlib.Path(__file__).resolve().parent / "fixtures"


@pytest.fixture(scope="session")
def fixtures_dir() -> pathlib.Path:
    return FIXTURES


@pytest.fixture(scope="session")
def tiny_source(tmp_path_factory):
    """(tiny.safetensors, config.json): the tiny golden weights without the track head (the CLI never uses it)
    and their config in our format, the converter's inputs for the CLI / pipeline / fault tests."""
    import json

    from safetensors.numpy import load_file, save_file

    from httm_jax.models.vggt import VGGTConfig

    tiny = FIXTURES / "tiny"
    d = tmp_path_factory.mktemp("tiny_source")
    state = {k: v for k, v in load_file(tiny / "weights.safetensors").items() if not k.startswith("track_head.")}
    save_file(state, d / "tiny.safetensors")
    cfg = VGGTConfig.from_reference_json(tiny / "config.json", enable_track=False)
    (d / "config.json").write_text(json.dumps(cfg.to_dict()))
    return d / "tiny.safetensors", d / "config.json"
