"""`httm-vggt bench`: the whole-model latency benchmark, dense / fastvggt / httm with random weights
(httm_jax.run.bench.benchmark; benchmarks/latency.py is the same with every knob)."""

from __future__ import annotations

import argparse

from httm_jax.cli.common import DTYPES, EXIT_OK, CLIError, add_repeats, check_repeats, consoles
from httm_jax.ops.config import MERGE_NAMES
from httm_jax.utils.preprocess import check_patch_multiple


def add_parser(sub) -> None:
    b = sub.add_parser("bench", help="latency benchmark: dense / fastvggt / httm, random weights (httm_jax.run.bench)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    b.add_argument("--frames", default="2,4,8", help="comma-separated frame counts")
    b.add_argument("--merge", default=",".join(MERGE_NAMES), help="merges to time, comma-separated")
    b.add_argument("--dtype", choices=DTYPES, default="float32")
    b.add_argument("--height", type=int, default=112, help="image height (multiple of 14)")
    b.add_argument("--width", type=int, default=154, help="image width (multiple of 14)")
    add_repeats(b, "timed runs after the compiling one")
    b.add_argument("--json", default=None, metavar="FILE", help="also write the result as JSON (default: none)")
    b.add_argument("--force", action="store_true", help="replace an existing --json file written by bench")
    b.add_argument("--quiet", action="store_true", help="no progress output (the summary table is still printed)")
    b.add_argument("--config", default=None, help="architecture JSON (default: VGGT-1B), random weights")
    b.set_defaults(func=run)


def run(args) -> int:
    out_console, _ = consoles(args.quiet)
    try:
        frames = [int(x) for x in args.frames.split(",") if x.strip()]
    except ValueError:
        raise CLIError(f"--frames {args.frames!r} must be a comma-separated list of integers, e.g. 8,16,32") from None
    if not frames or min(frames) < 1:
        raise CLIError(f"--frames {args.frames!r} must list frame counts >= 1")
    methods = [m.strip() for m in args.merge.split(",") if m.strip()]
    unknown = [m for m in methods if m not in MERGE_NAMES]
    if unknown or not methods:
        raise CLIError(f"--merge {args.merge!r}: unknown merge {unknown}; choose from {', '.join(MERGE_NAMES)} "
                       "(comma-separated)")
    check_patch_multiple("--height", args.height)
    check_patch_multiple("--width", args.width)
    check_repeats(args)
    from httm_jax.run import bench

    result = bench.benchmark(frames, methods=methods, height=args.height, width=args.width, dtype=args.dtype,
                             repeats=args.repeats, out=args.json, config=args.config, force=args.force,
                             log=(lambda msg: None) if args.quiet else print)
    _print_rows(out_console, result["rows"])
    return EXIT_OK


def _print_rows(console, rows) -> None:
    """The benchmark's rows as one table: a column per key any row has, or, when that is wider than the
    console, turned (a row per key, a column per frame count), so that no cell is cut short."""
    from rich.table import Table

    cols = list(dict.fromkeys(k for r in rows for k in r))
    cells = [[_cell(r.get(c)) for c in cols] for r in rows]
    widths = [max([len(str(c))] + [len(row[j]) for row in cells]) for j, c in enumerate(cols)]
    table = Table(title="httm-vggt bench")
    if sum(widths) + 3 * len(cols) + 1 <= console.width:
        for c in cols:
            table.add_column(str(c), justify="right", no_wrap=True)
        for row in cells:
            table.add_row(*row)
    else:
        table.add_column("frames", no_wrap=True)
        for r in rows:
            table.add_column(str(r.get("frames", "")), justify="right", no_wrap=True)
        for j, c in enumerate(cols):
            if c != "frames":
                table.add_row(str(c), *[row[j] for row in cells])
    console.print(table)


def _cell(v) -> str:
    return "" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v)
