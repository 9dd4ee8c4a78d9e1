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
import hashlib
import json
import os
import pathlib
import re
import shlex
import warnings
from typing import Any, Callable, Iterator, Mapping

from httm_jax.weights import checkpoint as ckpt
from httm_jax import safety

# model.safetensors, then model.pt: the order VGGT.from_pretrained prefers them in; then the file that
# facebook/VGGT_tracker_fixed (the checkpoint of FastVGGT's and the HTTM paper's evaluations) holds
WEIGHTS_FILES = ("model.safetensors", "model.pt", "model_tracker_fixed_e20.pt")
CONFIG_FILE = "config.json"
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


# ------------------------------------------------------------------------------------------ configs
def config_of(config: Any, *, where: str = "config"):
    """A VGGTConfig from config= (a VGGTConfig, a dict in either config.json form, or a JSON file path)."""
    from httm_jax.weights.convert import config_from_dict, load_config
    from httm_jax.models.vggt import VGGTConfig

    if config is None or isinstance(config, VGGTConfig):
        return config
    if isinstance(config, Mapping):
        return config_from_dict(dict(config), where)
    if isinstance(config, (str, os.PathLike)):
        return load_config(config)
    raise TypeError(f"config must be a VGGTConfig, a dict or a JSON path; got {type(config).__name__}")


def read_repo_config(path: pathlib.Path | None, label: str):
    """VGGTConfig from a repo's config.json (None: no config.json, the VGGT-1B default). A file in neither
    form is a ConfigError naming its keys and the fix."""
    from httm_jax.weights.convert import ConfigError, config_from_dict
    from httm_jax.models.vggt import VGGTConfig

    if path is None:
        return VGGTConfig()
    try:
        d = json.loads(pathlib.Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{label}: {CONFIG_FILE} is not a JSON file ({e})") from None
    try:
        return config_from_dict(d, f"{label}: {CONFIG_FILE}")
    except ConfigError as e:
        keys = sorted(d) if isinstance(d, dict) else type(d).__name__
        raise ConfigError(f"{e}\n  its keys: {keys}\n  a VGGT {CONFIG_FILE} holds VGGT's init arguments (img_size, "
                          "patch_size, embed_dim, enable_camera / enable_point / enable_depth / enable_track) or "
                          "httm_jax's VGGTConfig.to_dict(); pass the architecture yourself: config=VGGTConfig(...) "
                          "or a JSON path (httm-vggt-convert --config JSON)") from None


# ------------------------------------------------------------------------------------------ the cache
@dataclasses.dataclass(frozen=True)
class Resolved:
    """A converted checkpoint folder ready for httm_jax.weights.checkpoint.load_pretrained, and where it came from.

    source: the torch file it was converted from (None: a folder converted by the user); cached: it lives
    in cache_dir() (ours to rebuild); key: the cache key recorded in its manifest ("cache_key")."""

    folder: pathlib.Path
    label: str
    source: pathlib.Path | None = None
    config: Any = None
    dtype: str = "float32"
    key: Mapping[str, Any] | None = None

    @property
    def cached(self) -> bool:
        return self.key is not None


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def _safe(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", s)[:80] or "_"


def _stored_dtype(dtype: Any) -> str:
    """The dtype a conversion stores: bfloat16 when bf16 is asked for (half the disk), else float32
    (other dtypes are cast while loading)."""
    dt = ckpt.resolve_dtype(dtype)
    return "bfloat16" if dt is not None and dt.name == "bfloat16" else "float32"


def _entry_matches(folder: pathlib.Path, key: Mapping[str, Any]) -> bool:
    try:
        m = json.loads((folder / ckpt.MANIFEST_FILE).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(m, dict) and m.get("format") == ckpt.FORMAT and m.get("cache_key") == key


def _identity(folder: pathlib.Path) -> tuple | None:
    try:
        st = os.stat(folder / ckpt.MANIFEST_FILE)
    except OSError:
        return None
    return st.st_ino, st.st_mtime_ns


@contextlib.contextmanager
def _lock(entry: pathlib.Path):
    """One converter per cache key at a time (across processes): a file lock in cache_dir()/.locks."""
    from filelock import FileLock

    locks = cache_dir() / ".locks"
    try:
        locks.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise _cache_write_error(e, locks) from None
    with FileLock(str(locks / (_safe(entry.parent.name) + "--" + entry.name + ".lock"))):
        yield


def _cache_write_error(exc: BaseException, path: pathlib.Path) -> safety.OutputWriteError:
    e = exc if isinstance(exc, safety.OutputWriteError) else safety.write_error(exc, path)
    return safety.OutputWriteError(e.errno, f"{e.strerror} (the converted-checkpoint cache: set HTTM_JAX_CACHE "
                                   "to a folder with room, ~5 GB for VGGT-1B in float32; nothing was left "
                                   "behind)", e.filename)


def conversion_progress(enabled: bool = True, *, label: str = "converting", dst: Any = None):
    """(callbacks for convert_checkpoint, stop()): a rich bar on stderr over the tensors converted."""
    if not enabled:
        return {}, lambda: None
    from rich.console import Console
    from rich.progress import BarColumn, DownloadColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True, highlight=False, soft_wrap=True)
    progress = Progress(TextColumn("{task.description}"), BarColumn(),
                        TextColumn("{task.fields[done]:,}/{task.fields[count]:,} tensors"), DownloadColumn(),
                        TimeElapsedColumn(), console=console)
    state: dict[str, Any] = {}

    def on_start(n, nbytes):
        state["task"] = progress.add_task(label, total=max(nbytes, 1), done=0, count=n)
        progress.start()

    def on_tensor(key, arr):
        t = progress.tasks[0]
        progress.update(state["task"], advance=arr.nbytes, done=t.fields["done"] + 1)

    def on_save():
        progress.update(state["task"], description="converted")
        progress.stop()
        console.print(f"writing the orbax checkpoint{' to ' + str(dst) if dst else ''} ...")

    return {"on_start": on_start, "on_tensor": on_tensor, "on_save": on_save}, progress.stop


def _convert_into(entry: pathlib.Path, key: Mapping[str, Any], source: pathlib.Path, config: Any, dtype: str,
                  *, label: str, progress: bool, stale: tuple | None = None) -> None:
    """Convert source into the cache entry under the key's lock; a valid entry another process finished
    meanwhile is kept (unless it is the damaged one we saw: `stale`). A source that cannot be read is a
    SourceError naming `label` (the repo) and the file."""
    from httm_jax.weights.convert import SourceError, convert_checkpoint

    with _lock(entry):
        if _entry_matches(entry, key) and (stale is None or _identity(entry) != stale):
            return
        try:
            entry.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise _cache_write_error(e, entry.parent) from None
        if entry.exists() or entry.is_symlink():
            safety.remove_tree(entry, settle=0.0)       # the cache is ours: a damaged or stale entry goes
        callbacks, stop = conversion_progress(progress, label=f"converting {source.name}")
        try:
            convert_checkpoint(source, entry, config=config, dtype=dtype, extra={"cache_key": dict(key)},
                               **callbacks)
        except safety.OutputWriteError as e:
            raise _cache_write_error(e, entry) from None
        except SourceError as e:
            raise SourceError(f"{label}: {source.name} ({source}): {e}") from None
        finally:
            stop()


def _hub_key(files: HubFiles, config: Any, dtype: str) -> dict:
    from httm_jax.weights.convert import CONVERTER_VERSION

    return {"source": {"repo": files.repo_id, "commit": files.commit, "file": files.filename,
                       "file_hash": files.file_hash},
            "dtype": dtype, "config": _digest(config.to_dict())[:16], "converter_version": CONVERTER_VERSION}


def _file_key(path: pathlib.Path, config: Any, dtype: str) -> dict:
    from httm_jax.weights.convert import CONVERTER_VERSION

    real = pathlib.Path(os.path.realpath(path))
    st = os.stat(real)
    return {"source": {"path": str(real), "size": st.st_size, "mtime_ns": st.st_mtime_ns},
            "dtype": dtype, "config": _digest(config.to_dict())[:16], "converter_version": CONVERTER_VERSION}


def _entry_for(key: Mapping[str, Any]) -> pathlib.Path:
    src = key["source"]
    h = _digest(key)[:12]
    if "repo" in src:
        return (cache_dir() / "checkpoints" / ("models--" + src["repo"].replace("/", "--"))
                / f"{src['commit'][:12]}-{key['dtype']}-{h}")
    return (cache_dir() / "checkpoints" / ("files--" + _safe(pathlib.Path(src["path"]).stem))
            / f"{_digest(src['path'])[:8]}-{key['dtype']}-{h}")


def _local_source(path: pathlib.Path) -> tuple[pathlib.Path | None, pathlib.Path | None]:
    """(weights, config.json or None) of a local torch file or a folder holding model.safetensors / model.pt
    (a snapshot, e.g. `hf download --local-dir`); (None, None): any other folder, read as a converted one
    (httm_jax.weights.checkpoint names what it lacks)."""
    if path.is_dir():
        if not (path / ckpt.MANIFEST_FILE).is_file():
            for name in WEIGHTS_FILES:
                if (path / name).is_file():
                    cfg = path / CONFIG_FILE
                    return path / name, (cfg if cfg.is_file() else None)
        return None, None
    if path.suffix.lower() not in _TORCH_SUFFIXES:
        raise ckpt.CheckpointError(f"{path} is a file but not a torch checkpoint ({', '.join(_TORCH_SUFFIXES)}); "
                                   "pass a converted folder, a .safetensors / .pt file or a hub repo id")
    return path, None


def resolve(name_or_path: str | os.PathLike, *, revision: str | None = None, token: Any = None,
            local_files_only: bool = False, dtype: Any = None, config: Any = None,
            progress: bool = True) -> Resolved:
    """A converted checkpoint folder for any name (see the module docstring): a converted folder as it is;
    a torch file, a snapshot folder or a hub repo converted into cache_dir() once per key.

    config: the architecture of a torch file or repo (a VGGTConfig, a dict or a JSON path); default: the
    repo's / snapshot folder's config.json, else VGGT-1B. dtype: the dtype to be loaded (bfloat16 is stored
    as bfloat16, everything else as float32).
    """
    name = parse_name(name_or_path)
    label = str(name_or_path)
    want = config_of(config, where="config=")
    stored = _stored_dtype(dtype)
    if name.kind == "hub":
        if revision is not None and name.revision is not None and revision != name.revision:
            raise ValueError(f"{label} names revision {name.revision!r} but revision={revision!r} was passed; "
                             "give one")
        try:
            files = resolve_hub(name.repo_id, revision=revision or name.revision, token=token,
                                local_files_only=local_files_only, progress=progress, need_config=want is None)
        except HubError as e:
            if isinstance(name_or_path, str) and name_or_path.startswith(HUB_PREFIX):
                raise
            raise HubError(f"{e}\n(read as a hub repo id: there is no local file or folder {label!r} here)"
                           ) from None
        cfg = want if want is not None else read_repo_config(files.config, f"{files.repo_id}@{files.commit[:12]}")
        key = _hub_key(files, cfg, stored)
        source = files.weights
        label = f"{files.repo_id}@{files.commit[:12]}"
    else:
        path = name.path
        if revision is not None or token is not None:
            raise ValueError(f"{label} is a local path: revision= and token= apply to hub repo ids only")
        if not (path.exists() or path.is_symlink()):
            hint = (f"; for the hub write ORG/NAME, e.g. {KNOWN_REPOS[0]}" if "/" not in str(path) else
                    "; it is not a hub repo id either (ORG/NAME)")
            raise FileNotFoundError(f"no checkpoint at {path}: no such file or folder{hint}; or convert a torch "
                                    f"checkpoint there with `httm-vggt-convert SRC {path}`")
        source, cfg_file = _local_source(path)
        if source is None:
            if want is not None:
                raise ValueError(f"{label} is a converted checkpoint with its own config: config= applies to torch "
                                 "files and hub repos (change fields with overrides=)")
            return Resolved(path, label)
        cfg = want if want is not None else read_repo_config(cfg_file, str(path))
        key = _file_key(source, cfg, stored)
    entry = _entry_for(key)
    if not _entry_matches(entry, key):
        _convert_into(entry, key, source, cfg, stored, label=label, progress=progress)
    return Resolved(entry, label, source, cfg, stored, key)


def rebuild(r: Resolved, *, progress: bool = True) -> Resolved:
    """Convert a cached entry again (its data failed the checksums)."""
    _convert_into(r.folder, r.key, r.source, r.config, r.dtype, label=r.label, progress=progress,
                  stale=_identity(r.folder))
    return r


def load_pretrained(name_or_path: str | os.PathLike, *, dtype: Any = None, sharding: Any = None,
                    overrides: Mapping[str, Any] | None = None, verify: bool = True, revision: str | None = None,
                    token: Any = None, local_files_only: bool = False, config: Any = None,
                    progress: bool = True, on_note: Callable[[str], None] | None = None) -> tuple[Any, dict]:
    """(VGGT(config), {"params": ...}) from a hub repo id, a converted folder, or a torch file.

    name_or_path: "facebook/VGGT-1B" (or any repo laid out like it; "ORG/NAME@REV" pins a revision),
      a folder written by httm-vggt-convert, a .safetensors / .pt file, or a folder holding model.safetensors
      (+ config.json), e.g. from `hf download --local-dir` (the rule for names in the module docstring).
    revision: branch, tag or commit of a hub repo (default "main"); token: a hub token (default: HF_TOKEN or
      `hf auth login`'s); local_files_only (or HF_HUB_OFFLINE=1): the hub cache only, no network.
    config: the architecture of a torch file or repo (VGGTConfig, dict or JSON path; default: its
      config.json, else VGGT-1B). progress: huggingface_hub's download bar and a conversion bar (stderr).
    dtype, sharding, overrides, verify: as httm_jax.weights.checkpoint.load_pretrained (the loader of the converted
      folder). A cached conversion whose checksums fail is converted again (on_note is told; default: a
      warning).
    Raises HubError (the hub: gated, offline with nothing cached, no weights file, ...), ConfigError (a
    config.json we cannot map), FileNotFoundError, CheckpointError, httm_jax.safety.OutputWriteError
    (the cache cannot be written: full disk, read-only).
    """
    r = resolve(name_or_path, revision=revision, token=token, local_files_only=local_files_only, dtype=dtype,
                config=config, progress=progress)
    return load_resolved(r, dtype=dtype, sharding=sharding, overrides=overrides, verify=verify, progress=progress,
                         on_note=on_note)


def load_resolved(r: Resolved, *, progress: bool = True, on_note: Callable[[str], None] | None = None,
                  **kw: Any) -> tuple[Any, dict]:
    """httm_jax.weights.checkpoint.load_pretrained(r.folder, **kw); a cached conversion whose data is damaged is
    converted again (on_note is told; default: a warning) and loaded once more."""
    try:
        return ckpt.load_pretrained(r.folder, **kw)
    except ckpt.CorruptCheckpointError as e:
        if not r.cached:
            raise
        note = (f"the cached conversion of {r.label} at {r.folder} is damaged ({str(e).splitlines()[0][:200]}); "
                "converting it again")
        (on_note or (lambda s: warnings.warn(s, stacklevel=3)))(note)
        return ckpt.load_pretrained(rebuild(r, progress=progress).folder, **kw)


__all__ = ["HubError", "Name", "HubFiles", "Resolved", "WEIGHTS_FILES", "cache_dir", "hf_cache_dir",
           "hub_offline", "parse_name", "is_repo_id", "resolve_hub", "resolve", "rebuild", "load_pretrained",
           "load_resolved", "download_command", "conversion_progress", "read_repo_config", "config_of"]
