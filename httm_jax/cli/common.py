"""What the `httm-vggt` commands share: the error type and exit codes, the consoles, the progress bar over
stages, the model from --checkpoint (or random weights), and the options more than one command takes."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from typing import Callable, Optional, Sequence

EXIT_OK, EXIT_ERROR, EXIT_USAGE = 0, 1, 2
DTYPES = ("float32", "bfloat16")


class CLIError(Exception):
    """A user-facing error: printed as one message, exit code 1."""


def refuse_unused_options(args, options: dict, needs: str, present: bool) -> None:
    """The one rule for options that only shape another: CLIError naming them when an option of `options`
    ({"--flag": its default}) is set (differs from its default) while `needs` (the option(s) it shapes, e.g.
    "--ba" or "--colmap / --nerfstudio") is absent (`present` False)."""
    if present:
        return
    given = [flag for flag, default in options.items()
             if getattr(args, flag.lstrip("-").replace("-", "_")) != default]
    if given:
        many = "/" in needs
        raise CLIError(f"{' / '.join(given)} only {'apply' if len(given) > 1 else 'applies'} with {needs}: "
                       f"add {'one of them' if many else needs}, or drop {' / '.join(given)}")


# ---------------------------------------------------------------- consoles and progress

def consoles(quiet: bool):
    """(stdout console, stderr console for progress: silent with --quiet)."""
    from rich.console import Console

    return Console(file=sys.stdout, highlight=False), Console(file=sys.stderr, highlight=False, quiet=quiet)


def warn_console():
    """The stderr console of warnings: --quiet drops progress, never a warning."""
    from rich.console import Console

    return Console(file=sys.stderr, highlight=False)


class Stages:
    """A rich progress bar over named stages, recording each stage's wall time."""

    def __init__(self, names: Sequence[str], console):
        from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

        self.times: dict[str, float] = {}
        self._progress = Progress(SpinnerColumn(), TextColumn("[bold]{task.description:<22}"), BarColumn(),
                                  TextColumn("{task.completed}/{task.total}"), TimeElapsedColumn(),
                                  console=console, transient=False)
        self._task = self._progress.add_task("starting", total=len(names))

    def __enter__(self):
        self._progress.__enter__()
        return self

    def __exit__(self, *exc):
        return self._progress.__exit__(*exc)

    def run(self, name: str, fn, *args, **kwargs):
        self._progress.update(self._task, description=name)
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        self.times[name] = self.times.get(name, 0.0) + time.perf_counter() - t0
        self._progress.advance(self._task)
        return out

    def begin(self, name: str) -> None:
        """Start stage `name` (ended by `end`): for stages that another function's callbacks delimit."""
        self._progress.update(self._task, description=name)
        self._started = time.perf_counter()

    def end(self, name: str) -> None:
        self.times[name] = self.times.get(name, 0.0) + time.perf_counter() - self._started
        self._progress.advance(self._task)

    def log(self, msg: str) -> None:
        self._progress.console.print(msg)

    def warn(self, msg: str) -> None:
        """A warning: printed also with --quiet (which silences the progress console only)."""
        if self._progress.console.quiet:
            warn_console().print(msg)
        else:
            self._progress.console.print(msg)

    def detail(self, text: str) -> None:
        """Show `text` as the current stage's description (progress inside a long stage)."""
        self._progress.update(self._task, description=text)


def detail_progress(st: Stages, label: str) -> Callable[[str, int, int], None]:
    """on_step of a stage without compile / run phases (bundle adjustment, export): each step in the bar."""
    return lambda stage, done, total: st.detail(f"{label} {done}/{total}: {stage}")


class StepProgress:
    """on_step / on_compiled of run.reconstruct: ends the compile stage and starts the inference one, shows
    each step in the bar, logs once an ETA after the first DPT chunk (its time times the chunks left), and
    records each run's wall time (a run ends at its last step) in `runs`."""

    def __init__(self, st: Stages, compile_name: str, label: str, runs: list):
        self.st, self.compile_name, self.label, self.runs = st, compile_name, label, runs
        self.chunk_s: Optional[float] = None
        st.begin(compile_name)

    def compiled(self) -> None:
        self.st.end(self.compile_name)
        self.st.begin(self.label)
        self.t0 = self.last = self.run_start = time.perf_counter()

    def __call__(self, stage: str, done: int, total: int) -> None:
        now = time.perf_counter()
        took, self.last = now - self.last, now
        left = total - done
        if self.chunk_s is None and "head" in stage and "/" in stage:
            self.chunk_s = took
            self.st.log(f"{self.label}: {stage} took {took:.2f} s; ETA {took * left:.1f} s for the {left} "
                        f"chunk(s) left ({now - self.t0:.1f} s so far)")
        eta = f", ETA {self.chunk_s * left:.0f} s" if self.chunk_s is not None and left else ""
        self.st.detail(f"{self.label} {done}/{total}: {stage} done{eta}")
        if done == total:
            self.runs.append(now - self.run_start)
            self.run_start = now

    def finish(self) -> None:
        self.st.end(self.label)


# ---------------------------------------------------------------- the model

def checkpoint_is_local(name: str) -> bool:
    """--checkpoint names a file or folder on this machine (an input the outputs must not overwrite)."""
    from httm_jax.weights import hub

    return hub.parse_name(name).kind == "local"


def resolve_checkpoint(checkpoint: str, *, quiet: bool = False):
    """--checkpoint (a hub repo id, a converted folder, a torch file) -> httm_jax.weights.cache.Resolved: downloaded and
    converted once into the cache, with huggingface_hub's bar and a conversion bar unless --quiet."""
    from httm_jax.weights.errors import ConfigError
    from httm_jax.weights.load import resolve
    from httm_jax.weights import hub

    try:
        return resolve(checkpoint, progress=not quiet)
    except FileNotFoundError as e:
        raise CLIError(f"checkpoint not found: {e}") from None
    except (hub.HubError, ConfigError) as e:
        raise CLIError(f"--checkpoint {checkpoint}: {e}") from None


def load_model(*, checkpoint: Optional[str], config_json: Optional[str], dtype: str, seed: int,
               log: Callable[[str], None], frames_chunk: Optional[int] = None, track_head: bool = False,
               quiet: bool = False, resolved=None):
    """-> (config, params, random_weights: bool): the weights of --checkpoint (`resolved`: its
    resolve_checkpoint, when already done), else random ones of VGGT-1B or of the hidden --config architecture
    JSON (`config_json`; with a checkpoint it must match the stored config). track_head: keep (or initialise)
    the track head, which --ba needs; otherwise it is dropped."""
    from httm_jax.models.vggt import VGGTConfig
    from httm_jax.weights.config import read_config

    overrides = dict(enable_track=False, dtype=dtype)
    if frames_chunk is not None:
        overrides["dpt_frames_chunk"] = frames_chunk
    if checkpoint:
        resolved = resolved or resolve_checkpoint(checkpoint, quiet=quiet)
        from httm_jax.weights.load import load_resolved

        try:
            model, params = load_resolved(resolved, dtype=None, progress=False, on_note=log)
        except FileNotFoundError as e:
            raise CLIError(f"cannot load checkpoint {checkpoint}: {e}") from None
        except (ValueError, KeyError, TypeError) as e:
            raise CLIError(f"checkpoint {checkpoint} does not match its config (or is not a checkpoint written by "
                           f"httm-vggt-convert):\n{e}") from None
        config = dataclasses.replace(model.config, **overrides)
        if config_json:
            want = read_config(config_json, **overrides)
            if dataclasses.replace(want, merge=None) != dataclasses.replace(config, merge=None):
                raise CLIError(f"--config {config_json} does not match the config stored in checkpoint {checkpoint}")
        if track_head:
            from httm_jax.run import require_track_head

            require_track_head(params)                      # before inference, not after it
        else:
            params = _drop_track(params)
        return config, params, False

    config = (read_config(config_json, **overrides) if config_json
              else VGGTConfig(**overrides))
    from httm_jax.models.vggt import random_params

    arch = "VGGT-1B" if not config_json else f"the architecture of {config_json}"
    log(f"[bold yellow]No --checkpoint: running {arch} with RANDOM weights.[/] Depth, cameras and points "
        "are meaningless; the timings are real. Convert the released weights with httm-vggt-convert and pass "
        "--checkpoint for real reconstructions.")
    # the track head too (the forward pass still runs without it)
    init_cfg = dataclasses.replace(config, enable_track=True) if track_head else config
    return config, random_params(init_cfg, seed=seed), True


def _drop_track(params):
    inner = params.get("params", params) if hasattr(params, "get") else params
    if hasattr(inner, "items") and "track_head" in inner:
        inner = {k: v for k, v in inner.items() if k != "track_head"}
        return {"params": inner} if "params" in params else inner
    return params


# ---------------------------------------------------------------- options more than one command takes

def _seed(text: str) -> int:
    """argparse type of --seed: an integer >= 0 (argparse names the option in its error)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{v} must be >= 0 (a PRNG seed)")
    return v


def add_seed(parser, help: str = "PRNG seed of the random weights (>= 0)") -> None:
    """--seed N: an integer >= 0, refused by argparse otherwise (usage error, exit 2)."""
    parser.add_argument("--seed", type=_seed, default=0, help=help)


def add_repeats(parser, what: str) -> None:
    """--repeats N (default 2), `what` the repeated thing; check_repeats refuses N < 1 naming it."""
    parser.add_argument("--repeats", type=int, default=2, help=what)
    parser.set_defaults(repeats_what=what)


def check_repeats(args) -> None:
    if args.repeats < 1:
        raise CLIError(f"--repeats {args.repeats} must be >= 1 ({args.repeats_what})")


def doc_from(module, marker: str) -> str:
    """The part of `module`'s docstring from `marker` on (a command's epilog: layouts, ground truths)."""
    doc = module.__doc__ or ""
    return doc[doc.index(marker):] if marker in doc else doc


def _devices(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a device count (an integer >= 1; 1: one device)")
    return n


def add_devices(parser) -> None:
    """--devices N: the local devices to split the frames over (an integer >= 1, refused by argparse otherwise);
    absent: httm_jax.parallel.device_memory.plan_devices chooses (one device, or every local accelerator when
    several are present and one device's plan does not fit)."""
    parser.add_argument("--devices", type=_devices, default=None, metavar="N",
                        help="split the frames over N local devices (1: one device; the frame count must be a "
                             "multiple of N); default: one device, or all local GPUs when one GPU's memory plan "
                             "does not fit the frames")
