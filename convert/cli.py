"""`httm-vggt-convert SRC DST`: a torch VGGT checkpoint (.safetensors or .pt, or a hub repo id such as
facebook/VGGT-1B, downloaded through httm_jax.weights.hub with its config.json) -> httm_jax checkpoint folder.

Exit codes: 0 success; 1 error (unreadable / truncated / corrupt source, non-float or NaN/Inf tensors, bad
config, a DST we may not replace, write failure such as a full disk); 2 usage; 3 the checkpoint does not fit
the model config (a one-line diagnosis, then the missing, unexpected and mis-shaped keys, capped);
130 / 143 stopped by SIGINT (Ctrl-C) / SIGTERM (nothing is left behind).

--force replaces DST only when it is a checkpoint written by httm-vggt-convert; never a folder holding SRC,
the working folder, or a folder of other files.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Sequence

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_MISMATCH = 0, 1, 2, 3

_EPILOG = """\
examples:
  httm-vggt-convert facebook/VGGT-1B vggt_1b                  # from the hub (downloaded into its cache)
  httm-vggt-convert model.safetensors vggt_1b                 # VGGT-1B, float32
  httm-vggt-convert model.safetensors vggt_1b_bf16 --dtype bfloat16
  httm-vggt-convert model.safetensors --check                 # coverage from the header only
  httm-vggt-convert tiny.safetensors tiny --config config.json

then: model, params = httm_jax.load_pretrained("vggt_1b")
(httm_jax.load_pretrained("facebook/VGGT-1B") does the same in one step, cached)

exit codes: 0 ok, 1 error, 2 usage, 3 checkpoint does not fit the config.
.pt files need PyTorch: pip install "httm-jax[torch]".
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="httm-vggt-convert",
        description="Convert a PyTorch VGGT checkpoint (model.safetensors or model.pt) into an orbax checkpoint "
                    "folder (params + config) for httm_jax.load_pretrained.",
        epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src", metavar="SRC",
                   help="torch checkpoint: .safetensors (no torch needed) or .pt/.pth, or a hub repo id "
                        "(facebook/VGGT-1B, ORG/NAME@REVISION: model.safetensors, else model.pt, and its config.json)")
    p.add_argument("dst", metavar="DST", nargs="?", help="output folder (created; must not exist unless --force)")
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32",
                   help="dtype of the stored params (default: float32)")
    p.add_argument("--force", action="store_true",
                   help="replace an existing DST that is a checkpoint of ours (only once the new one is complete)")
    p.add_argument("--config", metavar="JSON",
                   help="model config: a VGGTConfig.to_dict() JSON or a reference constructor-arguments JSON "
                        "(default: VGGT-1B)")
    p.add_argument("--check", action="store_true",
                   help="read only SRC's header (names, shapes, dtypes) and report coverage; write nothing")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    return p


def _human_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:,.0f} {unit}" if unit == "B" else f"{n:,.2f} {unit}"
        n /= 1000
    return f"{n} B"  # pragma: no cover


def _console(stderr: bool = False):
    from rich.console import Console

    return Console(stderr=stderr, highlight=False, soft_wrap=True)


def _run_check(args, config, out) -> int:
    from httm_jax.weights.convert import check_checkpoint

    r = check_checkpoint(args.src, config)
    dtypes = ", ".join(f"{k} x{v}" for k, v in sorted(r.dtypes.items()))
    out.print(f"{r.source}: {r.format}, {r.tensors:,} tensors, {r.parameters:,} parameters, "
              f"{_human_bytes(r.nbytes)} ({dtypes})")
    out.print(f"model: {r.expected_parameters:,} parameters in {r.expected_leaves:,} leaves")
    for msg in r.problems:
        out.print(f"note: {msg}")
    if r.ok:
        out.print(f"coverage: complete: all {r.tensors:,} tensors map onto the model and fill all of its "
                  f"{r.expected_parameters:,} parameters")
        return EXIT_OK
    err = r.error
    out.print(f"coverage: INCOMPLETE: {len(err.missing)} missing, {len(err.unexpected)} unexpected, "
              f"{len(err.misshaped)} mis-shaped, {len(err.duplicated)} duplicated")
    print(_mismatch_text(args, config, err), file=sys.stderr)
    return EXIT_MISMATCH


def _mismatch_text(args, config, err) -> str:
    from httm_jax.weights.report import mismatch_report
    from httm_jax.weights.sources import open_source

    try:
        shapes = open_source(args.src).shapes()
    except Exception:  # noqa: BLE001 - the report still names the lists
        shapes = {}
    return f"{args.src}: " + mismatch_report(err, shapes, config, args.config)


def _run_convert(args, config, out) -> int:
    from httm_jax.weights.convert import convert_checkpoint
    from httm_jax.weights.cache import conversion_progress

    callbacks, stop = conversion_progress(not args.quiet, dst=args.dst)
    try:
        s = convert_checkpoint(args.src, args.dst, config=config, dtype=args.dtype, force=args.force, **callbacks)
    finally:
        stop()
    out.print(f"wrote {s.destination}: {s.tensors:,} tensors, {s.parameters:,} parameters, "
              f"{_human_bytes(s.bytes_written)} ({s.dtype}) from {_human_bytes(s.bytes_read)} read, "
              f"in {s.seconds:.1f} s (peak RSS {_human_bytes(s.peak_rss_bytes)})")
    out.print(f"load it with: model, params = httm_jax.load_pretrained({os.fspath(s.destination)!r})")
    return EXIT_OK


def _from_hub(args, config):
    """SRC a hub repo id (httm_jax.weights.hub.parse_name): download its weights (and config.json unless --config) into
    the hub cache with huggingface_hub's bar; args.src becomes the cached weights file. -> the config to use."""
    import httm_jax.weights.hub as hub
    from httm_jax.weights.config import read_config

    name = hub.parse_name(args.src)
    if name.kind != "hub":
        return config
    files = hub.resolve_hub(name.repo_id, revision=name.revision, progress=not args.quiet,
                            need_config=args.config is None)
    args.src = str(files.weights)
    if args.config is None:
        config = read_config(files.config)
    if not args.quiet:
        print(f"httm-vggt-convert: {files.repo_id}@{files.commit} ({files.filename}"
              f"{', ' + hub.CONFIG_FILE if files.config else ', no config.json: VGGT-1B'})", file=sys.stderr)
    return config


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_intermixed_args(argv)     # `SRC --check DST` as well as `SRC DST --check`
    except SystemExit as e:  # argparse prints its own message
        return int(e.code) if isinstance(e.code, int) else EXIT_USAGE
    if not args.check and not args.dst:
        parser.print_usage(sys.stderr)
        print("httm-vggt-convert: error: DST is required (or pass --check to only inspect SRC)", file=sys.stderr)
        return EXIT_USAGE
    if args.check and args.dst:
        print("httm-vggt-convert: note: --check writes nothing; DST is ignored", file=sys.stderr)

    from httm_jax.weights.convert import SourceError
    from httm_jax.weights.errors import ConfigError
    from httm_jax.weights.hub import HubError
    from httm_jax.safety import OutputWriteError, UnsafeOutputError
    from httm_jax.weights.keys import CheckpointMismatchError

    out = _console()
    t0 = time.perf_counter()
    config = None
    try:
        from httm_jax.weights.config import read_config

        config = read_config(args.config)
        config = _from_hub(args, config)
        if args.check:
            return _run_check(args, config, out)
        return _run_convert(args, config, out)
    except CheckpointMismatchError as e:
        print(f"httm-vggt-convert: {_mismatch_text(args, config, e)}", file=sys.stderr)
        return EXIT_MISMATCH
    except OutputWriteError as e:
        print(f"httm-vggt-convert: error: {e.strerror} (after {time.perf_counter() - t0:.1f} s; nothing was "
              "left behind)", file=sys.stderr)
        return EXIT_ERROR
    except (HubError, SourceError, ConfigError, UnsafeOutputError, FileExistsError, FileNotFoundError) as e:
        print(f"httm-vggt-convert: error: {e}", file=sys.stderr)
        return EXIT_ERROR
    except OSError as e:
        print(f"httm-vggt-convert: error: {e.filename or args.dst}: {e.strerror or e} "
              f"(after {time.perf_counter() - t0:.1f} s; nothing was written to {args.dst})", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("httm-vggt-convert: interrupted; nothing was written", file=sys.stderr)
        return 130


def console_main() -> None:
    """The `httm-vggt-convert` entry point: signals are handled by httm_jax.safety's guard (one line, temp
    folders removed, exit 128 + signal), then main()."""
    from httm_jax.safety import install_signal_guard

    install_signal_guard("httm-vggt-convert")
    sys.exit(main())


if __name__ == "__main__":  # pragma: no cover
    console_main()
