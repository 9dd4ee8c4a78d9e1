"""load_pretrained's names that say nothing of themselves: an empty name, a local folder shadowing a hub repo
id, and a checkpoint whose every key carries one wrapper's prefix ("module."): each message names the fix."""
import pytest

from httm_jax.weights.errors import CheckpointError
from httm_jax.weights.keys import CheckpointMismatchError
from httm_jax.weights.load import load_pretrained


def test_an_empty_name_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)                    # "" would otherwise be the working folder
    for name in ("", "  "):
        with pytest.raises(ValueError, match="the checkpoint name is empty: pass a hub repo id"):
            load_pretrained(name)


def test_a_local_folder_shadowing_a_repo_id_says_hf_picks_the_hub(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "facebook" / "VGGT-1B").mkdir(parents=True)
    (tmp_path / "facebook" / "VGGT-1B" / "notes.txt").write_text("mine")
    with pytest.raises(CheckpointError, match=r"facebook/VGGT-1B is a local folder, which wins over the hub repo "
                                              r"of that name.*for the hub repo write hf://facebook/VGGT-1B"):
        load_pretrained("facebook/VGGT-1B")


@pytest.mark.parametrize("prefix", ["module.", "model."])
def test_keys_with_one_extra_prefix_are_named_with_the_fix(tmp_path, tiny_source, prefix):
    from safetensors.numpy import load_file, save_file

    src, config = tiny_source
    state = load_file(src)
    save_file({prefix + k: v for k, v in state.items()}, tmp_path / "wrapped.safetensors")
    with pytest.raises(CheckpointMismatchError) as e:
        load_pretrained(str(tmp_path / "wrapped.safetensors"), config=str(config), progress=False)
    msg = str(e.value)
    assert f"every key of the checkpoint carries the prefix {prefix!r}" in msg, msg
    assert "without it the keys fit the model" in msg
    assert f"k.removeprefix({prefix!r})" in msg and "--config" not in msg
    assert len(msg.splitlines()) < 8                       # not every key listed
