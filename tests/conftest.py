"""Test-wide JAX settings (tests/_jax_env.py: CPU only, fp32 with highest matmul precision, a persistent
compile cache), set before jax is imported anywhere, which is why they come first in conftest.
"""
import pathlib

from _jax_env import configure_jax

configure_jax()

import pytest  # noqa: E402

FIXTURES = pathlib.Path(__file__).resolve().parent / "fixtures"


@pytest.fixture(autouse=True, scope="session")
def _converted_checkpoint_cache(tmp_path_factory):
    """httm_jax.weights.hub's cache of converted checkpoints in a temporary folder: no test writes ~/.cache/httm_jax
    (tests/weights/test_hub.py points each test at its own)."""
    import os

    old = os.environ.get("HTTM_JAX_CACHE")
    os.environ["HTTM_JAX_CACHE"] = str(tmp_path_factory.mktemp("httm_jax_cache"))
    yield
    if old is None:
        os.environ.pop("HTTM_JAX_CACHE", None)
    else:
        os.environ["HTTM_JAX_CACHE"] = old


@pytest.fixture(scope="session")
def fixtures_dir() -> pathlib.Path:
    return FIXTURES


@pytest.fixture(scope="session")
def tiny_source(tmp_path_factory):
    """(tiny.safetensors, config.json): the tiny golden weights without the track head (only --ba uses it:
    tiny_track_checkpoint) and their config in our format, the converter's inputs for the CLI / pipeline /
    fault tests."""
    import json

    from safetensors.numpy import load_file, save_file

    from httm_jax.models.vggt import VGGTConfig
    from httm_jax.weights.config import read_config

    tiny = FIXTURES / "tiny"
    d = tmp_path_factory.mktemp("tiny_source")
    state = {k: v for k, v in load_file(tiny / "weights.safetensors").items() if not k.startswith("track_head.")}
    save_file(state, d / "tiny.safetensors")
    cfg = read_config(tiny / "config.json", enable_track=False)
    (d / "config.json").write_text(json.dumps(cfg.to_dict()))
    return d / "tiny.safetensors", d / "config.json"


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_source, tmp_path_factory):
    """The tiny golden model converted with the real converter (httm-vggt-convert; track head left out: only
    --ba uses it): DIR/tiny in a folder of its own. One conversion for cli/test_cli, test_pipeline and test_faults;
    a test that alters a checkpoint alters a copy."""
    from convert.cli import main as convert_main

    src, config = tiny_source
    d = tmp_path_factory.mktemp("ckpt")
    assert convert_main([str(src), str(d / "tiny"), "--config", str(config), "-q"]) == 0
    return d / "tiny"


@pytest.fixture(scope="session")
def tiny_track_checkpoint(tmp_path_factory):
    """The whole tiny golden model, its track head included, converted with the real converter (for --ba)."""
    import json

    from convert.cli import main as convert_main
    from httm_jax.models.vggt import VGGTConfig
    from httm_jax.weights.config import read_config

    tiny = FIXTURES / "tiny"
    d = tmp_path_factory.mktemp("ckpt_track")
    cfg = read_config(tiny / "config.json")
    (d / "config.json").write_text(json.dumps(cfg.to_dict()))
    assert convert_main([str(tiny / "weights.safetensors"), str(d / "tiny"), "--config", str(d / "config.json"),
                         "-q"]) == 0
    return d / "tiny"


@pytest.fixture
def orbax_disk_full(monkeypatch):
    """Call it to make orbax's Checkpointer.save fail as a full disk does (a partial chunk written, then
    RESOURCE_EXHAUSTED with errno 28), for the converter's and the hub cache's disk-full tests."""
    import orbax.checkpoint as ocp

    def full(self, directory, *a, **k):
        pathlib.Path(directory).mkdir(parents=True, exist_ok=True)
        (pathlib.Path(directory) / "chunk").write_bytes(b"x" * 100)
        raise ValueError(f'RESOURCE_EXHAUSTED: Error writing local file "{directory}/x/0": No space left on '
                         "device [os_error_code='28']")

    return lambda: monkeypatch.setattr(ocp.Checkpointer, "save", full)
