"""Every name a VGGT checkpoint goes by: a Hugging Face hub repo, a converted folder, a torch file.

    model, params = httm_jax.load_pretrained("facebook/VGGT-1B")                 # download once, convert once
    model, params = httm_jax.load_pretrained("facebook/VGGT-1B", revision=COMMIT)  # pinned
    model, params = httm_jax.load_pretrained("vggt_1b")                          # a folder from httm-vggt-convert
    model, params = httm_jax.load_pretrained("model.safetensors")                # a torch file, converted once

Which is which (`parse_name`): a path-like object is a local path; "hf://ORG/NAME" is always the hub; a
string naming something that exists on disk is that local file or folder (a local path wins over a repo of
the same name: write hf://ORG/NAME for the repo); otherwise a valid repo id ("ORG/NAME", not ending in a
torch suffix) is the hub. "ORG/NAME@REV" pins a revision (a branch, tag or commit), like `revision=`.

A repo is read the way `VGGT.from_pretrained` (the official model's PyTorchModelHubMixin) reads it:
`model.safetensors`, else `model.pt` (loaded with weights_only; facebook/VGGT_tracker_fixed's
`model_tracker_fixed_e20.pt` last), and `config.json` when the repo has one
(VGGT's init arguments, img_size / patch_size / embed_dim / enable_*, or httm_jax's own VGGTConfig form).
Downloads go through huggingface_hub's `hf_hub_download`, into its cache (HF_HUB_CACHE, else HF_HOME/hub,
else ~/.cache/huggingface/hub; read from the environment on every call), with its progress bar;
`token=` / HF_TOKEN, `local_files_only=True` / HF_HUB_OFFLINE=1 (cache only, no network).

Converted checkpoints are cached (`cache_dir()`: $HTTM_JAX_CACHE, else $XDG_CACHE_HOME/httm_jax, else
~/.cache/httm_jax), one folder per key: repo, resolved commit hash, weights file and its hash (the blob's
sha256 that names it in the hub cache), stored dtype, config and converter version; for a local torch
file its real path, size and modification time instead of repo and commit. So the next load of the same
revision reads only the cache (the weights file is not opened), a new commit converts again, and a cache
whose checksums fail (httm_jax.weights.checkpoint) is converted again. Conversions hold a lock per key and write a
temporary folder renamed into place when complete (httm_jax.safety.atomic_dir): two processes never leave
a half-written cache, a full disk or a signal leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import pathlib
import re
import shlex
from typing import Any, Iterator

from httm_jax.weights.config import CONFIG_FILE

# model.safetensors, then model.pt: the order VGGT.from_pretrained prefers them in; then the file that
# facebook/VGGT_tracker_fixed (the checkpoint of FastVGGT's and the HTTM paper's evaluations) holds
WEIGHTS_FILES = ("model.safetensors", "model.pt", "model_tracker_fixed_e20.pt")
HUB_PREFIX = "hf://"
KNOWN_REPOS = ("facebook/VGGT-1B", "facebook/VGGT-1B-Commercial", "facebook/VGGT_tracker_fixed")
_TORCH_SUFFIXES = (".safetensors", ".pt", ".pth", ".bin", ".ckpt")
_COMMIT = re.compile(r"^[0-9a-f]{40}$")
_BLOB_HASH = re.compile(r"^(?:[0-9a-f]{40}|[0-9a-f]{64})$")


class HubError(ValueError):
    """A hub repo we cannot read (not found, gated, offline with nothing cached, no weights file we know);
    the message names the repo and the fix."""


# ------------------------------------------------------------------------------------------ environment
def _env_true(name: str) -> bool:
    return os.environ.get(name, "").strip().upper() in {"1", "ON", "YES", "TRUE"}


def _expand(p: str) -> pathlib.Path:
    return pathlib.Path(os.path.expandvars(os.path.expanduser(p)))


def _xdg_cache() -> pathlib.Path:
    return _expand(os.environ.get("XDG_CACHE_HOME") or os.path.join("~", ".cache"))


def hub_offline(local_files_only: bool = False) -> bool:
    """True when the hub must not be contacted: local_files_only, or HF_HUB_OFFLINE / TRANSFORMERS_OFFLINE set
    now (huggingface_hub reads them once, at import)."""
    return bool(local_files_only) or _env_true("HF_HUB_OFFLINE") or _env_true("TRANSFORMERS_OFFLINE")


def hf_cache_dir() -> pathlib.Path:
    """huggingface_hub's cache folder as the environment says now: HF_HUB_CACHE, else HUGGINGFACE_HUB_CACHE,
    else $HF_HOME/hub, else $XDG_CACHE_HOME/huggingface/hub (~/.cache/huggingface/hub); passed to every
    download as cache_dir (huggingface_hub itself reads these once, at import)."""
    for var in ("HF_HUB_CACHE", "HUGGINGFACE_HUB_CACHE"):
        if os.environ.get(var):
            return _expand(os.environ[var])
    home = os.environ.get("HF_HOME")
    return (_expand(home) if home else _xdg_cache() / "huggingface") / "hub"


def cache_dir() -> pathlib.Path:
    """Where converted checkpoints are cached: $HTTM_JAX_CACHE, else $XDG_CACHE_HOME/httm_jax (~/.cache/httm_jax)."""
    if os.environ.get("HTTM_JAX_CACHE"):
        return _expand(os.environ["HTTM_JAX_CACHE"])
    return _xdg_cache() / "httm_jax"


# ------------------------------------------------------------------------------------------ names
@dataclasses.dataclass(frozen=True)
class Name:
    """What a name_or_path refers to: kind "hub" (repo_id, revision or None) or "local" (path)."""

    kind: str
    repo_id: str | None = None
    revision: str | None = None
    path: pathlib.Path | None = None


def is_repo_id(s: str) -> bool:
    """"ORG/NAME" as the hub spells repo ids (huggingface_hub's validate_repo_id), not a torch file name."""
    if s.count("/") != 1 or s.lower().endswith(_TORCH_SUFFIXES) or s.startswith((".", "~", "/")):
        return False
    from huggingface_hub.utils import HFValidationError, validate_repo_id

    try:
        validate_repo_id(s)
    except HFValidationError:
        return False
    return True


def parse_name(name_or_path: str | os.PathLike) -> Name:
    """Local path or hub repo (the rule in the module docstring)."""
    if isinstance(name_or_path, os.PathLike):
        return Name("local", path=pathlib.Path(name_or_path))
    if not isinstance(name_or_path, str):
        raise TypeError(f"name_or_path must be a hub repo id, a folder or a file path; got "
                        f"{type(name_or_path).__name__}")
    s = name_or_path
    if s.startswith(HUB_PREFIX):
        repo, _, rev = s[len(HUB_PREFIX):].strip("/").partition("@")
        if not is_repo_id(repo):
            raise HubError(f"{s}: {repo!r} is not a hub repo id; write ORG/NAME, e.g. hf://facebook/VGGT-1B")
        return Name("hub", repo_id=repo, revision=rev or None)
    if os.path.lexists(s):
        return Name("local", path=pathlib.Path(s))
    repo, at, rev = s.partition("@")
    if is_repo_id(repo) and (not at or rev):
        return Name("hub", repo_id=repo, revision=rev or None)
    return Name("local", path=pathlib.Path(s))


# ------------------------------------------------------------------------------------------ hub files
@dataclasses.dataclass(frozen=True)
class HubFiles:
    """The files of one repo revision in the hub cache: weights (snapshots/COMMIT/FILE) and config.json."""

    repo_id: str
    revision: str
    commit: str
    filename: str
    weights: pathlib.Path
    file_hash: str
    config: pathlib.Path | None


def download_command(repo_id: str, revision: str | None, files: Iterator[str] | tuple[str, ...] = (
        WEIGHTS_FILES[0], CONFIG_FILE)) -> str:
    """The `hf download` line that fills the hub cache this process reads with a repo's files."""
    return (f"hf download {repo_id} {' '.join(files)} --revision {shlex.quote(revision or 'main')} "
            f"--cache-dir {shlex.quote(str(hf_cache_dir()))}")


def _repo_cache(repo_id: str) -> pathlib.Path:
    return hf_cache_dir() / ("models--" + repo_id.replace("/", "--"))


def _offline_miss(repo_id: str, revision: str | None, what: str, *, offline: bool, cause: str = "",
                  files: tuple[str, ...] = (WEIGHTS_FILES[0], CONFIG_FILE)) -> HubError:
    why = ("offline (HF_HUB_OFFLINE=1 or local_files_only=True)" if offline
           else f"the hub cannot be reached ({cause or 'no connection'})")
    return HubError(f"{repo_id}@{revision or 'main'}: {why} and {what} not in the hub cache "
                    f"{hf_cache_dir()}. Download it where there is a network (then copy that cache folder here, or "
                    f"run it here once online):\n  {download_command(repo_id, revision, files)}\n"
                    f"it fills {_repo_cache(repo_id)}")


def _bar_class(progress: bool):
    """None (huggingface_hub's own bar) or a bar that never shows."""
    if progress:
        return None
    from huggingface_hub.utils import tqdm as hf_tqdm

    class _Silent(hf_tqdm):
        def __init__(self, *a, **k):
            k["disable"] = True
            super().__init__(*a, **k)

    return _Silent


def _download(repo_id: str, filename: str, *, revision: str, token: Any, offline: bool,
              progress: bool) -> pathlib.Path:
    """hf_hub_download into hf_cache_dir(); the hub's errors become HubError naming the fix, except
    EntryNotFoundError / LocalEntryNotFoundError (the caller decides what a missing file means)."""
    import huggingface_hub
    from huggingface_hub import errors as he

    kw = dict(revision=revision, cache_dir=str(hf_cache_dir()), token=token, local_files_only=offline)
    if not progress:
        kw["tqdm_class"] = _bar_class(progress)
    try:
        try:
            return pathlib.Path(huggingface_hub.hf_hub_download(repo_id, filename, **kw))
        except TypeError as e:        # a huggingface_hub without tqdm_class: its default bar
            if "tqdm_class" not in str(e) or "tqdm_class" not in kw:
                raise
            del kw["tqdm_class"]
            return pathlib.Path(huggingface_hub.hf_hub_download(repo_id, filename, **kw))
    except (he.EntryNotFoundError, he.LocalEntryNotFoundError):
        raise
    except he.GatedRepoError:
        have = ("the token given has no access yet" if token not in (None, False) or os.environ.get("HF_TOKEN")
                else "no token was given")
        raise HubError(f"{repo_id} is a gated repo and {have}: accept its licence at https://huggingface.co/"
                       f"{repo_id} (access is granted to your account), then give your token: set HF_TOKEN, run "
                       "`hf auth login`, or pass token=...") from None
    except he.RevisionNotFoundError:
        raise HubError(f"{repo_id} has no revision {revision!r} (a branch, tag or 40-character commit hash): "
                       f"check it on https://huggingface.co/{repo_id}/commits/main") from None
    except he.RepositoryNotFoundError:
        raise HubError(f"no hub repo {repo_id!r} (or it is private and no valid token was sent): check the name "
                       f"(e.g. {', '.join(KNOWN_REPOS)}); for a private repo set HF_TOKEN or run `hf auth login`"
                       ) from None
    except he.HfHubHTTPError as e:
        status = getattr(getattr(e, "response", None), "status_code", None)
        if status == 401:
            raise HubError(f"{repo_id}: the hub refused the token (401): set a valid HF_TOKEN or run "
                           "`hf auth login`") from None
        raise HubError(f"{repo_id}: the hub answered {status}: {str(e).splitlines()[0] if str(e) else e}") from None


def _repo_listing(repo_id: str, revision: str, token: Any, offline: bool) -> list[str]:
    """The files of a repo revision: from the hub, or offline its snapshot folder in the hub cache."""
    if not offline:
        with contextlib.suppress(Exception):  # the listing only enriches the message
            import huggingface_hub

            return sorted(huggingface_hub.list_repo_files(repo_id, revision=revision, token=token))
    commit = _cached_ref(repo_id, revision)
    if commit is None:
        return []
    snap = _repo_cache(repo_id) / "snapshots" / commit
    with contextlib.suppress(OSError):
        return sorted(str(p.relative_to(snap)) for p in snap.rglob("*") if not p.is_dir())
    return []


def _cached_ref(repo_id: str, revision: str) -> str | None:
    if _COMMIT.match(revision):
        return revision
    ref = _repo_cache(repo_id) / "refs" / revision
    with contextlib.suppress(OSError):
        return ref.read_text().strip() or None
    return None


def _file_hash(path: pathlib.Path) -> str:
    """The hash the hub cache names the file's blob by (sha256 for LFS files); without symlinks (a copy
    in the snapshot) the file's size and modification time."""
    real = pathlib.Path(os.path.realpath(path))
    if real != pathlib.Path(os.path.abspath(path)) and _BLOB_HASH.match(real.name):
        return real.name
    st = os.stat(path)
    return f"size{st.st_size}-mtime{st.st_mtime_ns}"


def resolve_hub(repo_id: str, *, revision: str | None = None, token: Any = None, local_files_only: bool = False,
                progress: bool = True, need_config: bool = True) -> HubFiles:
    """Download (or find in the hub cache) a repo revision's weights file and config.json.

    model.safetensors is preferred, model.pt the fallback; config.json is read at the same commit as the
    weights. Raises HubError: gated / missing repo or revision, offline with nothing cached (the
    `hf download` line to run), a repo with no weights file we know (what it holds).
    """
    from huggingface_hub import errors as he

    rev = revision or "main"
    offline = hub_offline(local_files_only)
    missing_here, cause, weights, filename = [], "", None, None
    for name in WEIGHTS_FILES:
        try:
            weights = _download(repo_id, name, revision=rev, token=token, offline=offline, progress=progress)
        except he.LocalEntryNotFoundError as e:
            if _cached_absent(repo_id, name, rev):
                continue
            missing_here.append(name)
            offline = offline or "offline" in type(e.__cause__).__name__.lower()
            cause = cause or (str(e.__cause__ or e).splitlines() or [""])[0][:160]
            continue
        except he.EntryNotFoundError:
            continue
        filename = name
        break
    if weights is None:
        if missing_here:
            raise _offline_miss(repo_id, revision, f"neither {' nor '.join(WEIGHTS_FILES)} is",
                                offline=offline, cause=cause)
        have = _repo_listing(repo_id, rev, token, offline)
        raise HubError(f"{repo_id}@{rev} holds no weights file we know ({' or '.join(WEIGHTS_FILES)}); it has: "
                       f"{', '.join(have) if have else '(nothing listed)'}. Use a repo laid out like "
                       f"{KNOWN_REPOS[0]}, or download its weights and pass the file path")
    commit = weights.parent.name
    if not _COMMIT.match(commit):
        raise HubError(f"{weights}: not in a hub cache snapshot folder (snapshots/COMMIT/{filename}); "
                       "pass the file path instead")
    config = None
    if need_config:
        config = _find_config(repo_id, revision, commit, token=token, offline=offline, progress=progress)
    return HubFiles(repo_id, rev, commit, filename, weights, _file_hash(weights), config)


def _cached_absent(repo_id: str, filename: str, revision: str) -> bool:
    """The hub cache records that the revision has no such file (its .no_exist marker)."""
    import huggingface_hub

    return huggingface_hub.try_to_load_from_cache(repo_id, filename, cache_dir=str(hf_cache_dir()),
                                                  revision=revision) is huggingface_hub._CACHED_NO_EXIST


def _find_config(repo_id, revision, commit, *, token, offline, progress) -> pathlib.Path | None:
    """config.json of the commit; None when the repo has none (the hub said so, or its cache records it)."""
    from huggingface_hub import errors as he

    try:
        return _download(repo_id, CONFIG_FILE, revision=commit, token=token, offline=offline, progress=progress)
    except he.LocalEntryNotFoundError as e:
        if _cached_absent(repo_id, CONFIG_FILE, commit):
            return None
        raise _offline_miss(repo_id, revision, f"its {CONFIG_FILE} (commit {commit}) is", offline=offline,
                            cause=(str(e.__cause__ or e).splitlines() or [""])[0][:160],
                            files=(CONFIG_FILE,)) from None
    except he.EntryNotFoundError:
        return None


__all__ = ["HubError", "Name", "HubFiles", "WEIGHTS_FILES", "cache_dir", "hf_cache_dir", "hub_offline",
           "parse_name", "is_repo_id", "resolve_hub", "download_command"]
