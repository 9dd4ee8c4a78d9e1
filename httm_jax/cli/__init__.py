"""`httm-vggt`: reconstruct a folder of frames with VGGT (+ HTTM), evaluate a reconstruction, benchmark.

    httm-vggt reconstruct [IMAGES_DIR | FILES ...] --out DIR [--checkpoint CKPT] [--merge httm|fastvggt|dense]
    httm-vggt reconstruct clip.mp4 --out DIR --fps 2 [--max-frames N] [--colmap] [--glb]
    httm-vggt reconstruct IMAGES_DIR --out DIR --checkpoint CKPT --colmap --nerfstudio --ba [--shared-camera]
    httm-vggt view DIR
    httm-vggt eval PRED GT [--protocol sim3|fastvggt]
    httm-vggt eval-dataset {7scenes,nrgbd} --root DIR --checkpoint CKPT --out DIR [--method dense fastvggt httm]
    httm-vggt eval-dataset scannet --root DIR --gt-mesh SCANS --frames 500|1000 --checkpoint CKPT --out DIR
    httm-vggt bench [--frames 8,16,32]
    httm-vggt study FRAMES_DIR [--checkpoint CKPT] --grid q=0.1,0.15,0.2 kv=0.2,0.25,0.3 [--options ...]

`reconstruct` without images uses the sample frames bundled in the package; without --checkpoint it runs the
VGGT-1B architecture with random weights (the geometry is meaningless, the timings are real).

One module per command (`add_parser(subparsers)`, `run(args) -> int`), the shared parts in `common`.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Optional, Sequence

from httm_jax.cli import bench, eval_dataset, evaluate, reconstruct, study, view
from httm_jax.cli.common import EXIT_ERROR, EXIT_OK, EXIT_USAGE, CLIError

__all__ = ["main", "console_main", "build_parser", "CLIError", "EXIT_OK", "EXIT_ERROR", "EXIT_USAGE"]

COMMANDS = {"reconstruct": reconstruct, "view": view, "eval": evaluate, "eval-dataset": eval_dataset,
            "bench": bench, "study": study}


def build_parser() -> argparse.ArgumentParser:
    from httm_jax import __version__

    parser = argparse.ArgumentParser(prog="httm-vggt", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"httm-vggt {__version__}")
    parser.add_argument("--no-compile-cache", action="store_true",
                        help="compile from scratch, without JAX's persistent compilation cache (default: on, in "
                             "~/.cache/httm_jax/compile-cache or $HTTM_JAX_COMPILE_CACHE; 0 there turns it off)")
    sub = parser.add_subparsers(dest="command", metavar="{" + ",".join(COMMANDS) + "}")
    for module in COMMANDS.values():
        module.add_parser(sub)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return EXIT_USAGE
    from httm_jax.io import MissingExtraError
    from httm_jax.run.compile_cache import ENV, enable_compile_cache

    if getattr(args, "no_compile_cache", False):
        os.environ[ENV] = "0"              # off for every later enable_compile_cache of the command too
    enable_compile_cache(not getattr(args, "no_compile_cache", False))   # before anything compiles
    try:
        return args.func(args)
    except (CLIError, ValueError, OSError, NotImplementedError, MissingExtraError) as e:
        from httm_jax.safety import OutputWriteError

        msg = e.strerror if isinstance(e, OutputWriteError) else e
        print(f"httm-vggt {args.command}: error: {msg}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print(f"httm-vggt {args.command}: interrupted; nothing was written", file=sys.stderr)
        return 130


def console_main() -> None:
    """The `httm-vggt` entry point: Ctrl-C / SIGTERM / SIGHUP go to httm_jax.safety's guard (temporary
    folders removed, one line, exit 128 + signal; no exception inside XLA compilation), then main()."""
    from httm_jax.parallel.device_memory import default_mem_fraction
    from httm_jax.safety import install_signal_guard

    default_mem_fraction()  # JAX's allocator may take more than its default 75% of the GPU
    install_signal_guard("httm-vggt")
    sys.exit(main())
