"""`httm-vggt study`: one dense reference, then a grid of merge settings: error vs dense (and GT) against
attention cost, a JSON and a Pareto plot (httm_jax.eval.study)."""

from __future__ import annotations

import argparse
import dataclasses
import pathlib

from httm_jax.cli.common import (DTYPES, EXIT_OK, CLIError, add_repeats, add_seed, check_repeats, consoles,
                                 load_model)
from httm_jax.utils.preprocess import check_patch_multiple


def add_parser(sub) -> None:
    st = sub.add_parser(
        "study", help="choose a merge setting: error vs dense (and GT) against attention cost over a grid",
        description="One dense reference, then every grid point (q: kept query fraction = centroids + "
                    "outliers, kv: kept key fraction; the paper: q 0.2 / kv 0.3) x option set. Writes a JSON "
                    "(errors vs dense and vs --gt, tokens kept and merge quality per layer, attention FLOPs and "
                    "time) and a Pareto plot beside it.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    st.add_argument("images", nargs="*", metavar="FRAMES_DIR | FILES",
                    help="a folder of frames (name order) or image files; none: bundled samples")
    st.add_argument("--checkpoint", metavar="NAME",
                    help="hub repo id, converted folder or torch file (without: RANDOM VGGT-1B weights)")
    st.add_argument("--grid", nargs="+", default=["q=0.1,0.15,0.2", "kv=0.2,0.25,0.3"], metavar="KEY=V,V",
                    help="kept fractions: q=... kv=...")
    st.add_argument("--options", nargs="+", default=["paper"], metavar="SET",
                    help="option sets run on the whole grid: paper, or KEY=VALUE[+KEY=VALUE] of HTTMConfig fields "
                         "(dst_ratio=0.5, spatial_tile=8x16, proportional_attention=1, ...) or "
                         "schedule=ramp_up|ramp_down")
    st.add_argument("--gt", metavar="GT", help="ground truth as for `httm-vggt eval` (scored for every config)")
    st.add_argument("--depth-scale", type=float, default=1000.0, help="GT 16-bit depth PNG value per metre")
    st.add_argument("--pose-convention", choices=("opencv", "opengl"), default="opencv")
    st.add_argument("--out", default="study.json", metavar="FILE.json", help="the JSON (PNG beside it)")
    st.add_argument("--force", action="store_true", help="replace an existing --out")
    st.add_argument("--max-frames", type=int, default=None, metavar="N", help="use the first N frames")
    st.add_argument("--width", type=int, default=None, metavar="W",
                    help="rescale the preprocessed frames to width W (multiple of 14) for a quick look")
    st.add_argument("--mode", choices=("crop", "pad"), default="crop")
    st.add_argument("--dtype", choices=DTYPES, default="float32")
    add_repeats(st, "timed attention calls per setting")
    st.add_argument("--error", choices=("depth", "points", "pose_enc"), default="points",
                    help="the error on the plot's y axis")
    st.add_argument("--no-point-head", action="store_true",
                    help="leave the point head out (faster; points = depth unprojected with the cameras)")
    st.add_argument("--no-plot", action="store_true", help="skip the PNG (no matplotlib needed)")
    add_seed(st)
    st.add_argument("--quiet", action="store_true")
    st.add_argument("--config", help=argparse.SUPPRESS)      # tests: architecture JSON (reference format)
    st.set_defaults(func=run)


def _check_args(args) -> None:
    """Refuse, before any work, study options that would do nothing or something else."""
    check_repeats(args)
    if args.max_frames is not None and args.max_frames < 1:
        raise CLIError(f"--max-frames {args.max_frames} must be >= 1 (leave it out to use every frame)")
    if args.width is not None:
        check_patch_multiple("--width", args.width)


def _rescaled(images, width: int):
    """[S, H, W, 3] in [0, 1] -> [S, H', width, 3] (bicubic; H' the nearest multiple of 14, at least 14)."""
    import numpy as np
    from PIL import Image

    h = max(14, round(images.shape[1] * width / images.shape[2] / 14) * 14)
    return np.stack([np.asarray(Image.fromarray(np.uint8(np.round(x * 255))).resize(
        (width, h), Image.BICUBIC), np.float32) / 255.0 for x in images])


def run(args) -> int:
    out_console, err_console = consoles(args.quiet)
    from httm_jax.eval import study

    grid = study.parse_grid(args.grid)
    option_sets = [study.parse_options(o) for o in args.options]
    out = pathlib.Path(args.out)
    if out.suffix != ".json":
        raise CLIError(f"--out {out} must name a .json file (the Pareto plot is written beside it as .png)")
    _check_args(args)
    from httm_jax.safety import check_output_file

    study_inputs = [*args.images, *([args.gt] if args.gt else []), *([args.checkpoint] if args.checkpoint else [])]
    for target in [out] + ([] if args.no_plot else [out.with_suffix(".png")]):
        check_output_file(target, force=args.force, inputs=study_inputs, option="--out", frame_folders=args.images)
    if args.gt and args.width is not None:
        raise CLIError("--width rescales the frames, so the ground-truth pixels no longer match: leave out --width "
                       "(or --gt)")
    from httm_jax.run import collect_inputs, load_frames

    source = collect_inputs(args.images)
    if args.max_frames is not None:
        source = dataclasses.replace(source, paths=source.paths[:args.max_frames])
    frames = load_frames(source, mode=args.mode)
    images = frames.images
    if args.width is not None:
        images = _rescaled(images, args.width)
    config, params, random_weights = load_model(checkpoint=args.checkpoint, config_json=args.config,
                                                dtype=args.dtype, seed=args.seed, log=err_console.print,
                                                quiet=args.quiet)
    if args.no_point_head:
        config = dataclasses.replace(config, enable_point=False)
    variants = study.grid_variants(config, grid, option_sets)
    n = len(frames.names)
    err_console.print(f"study: {n} frames {images.shape[1]}x{images.shape[2]}, dense + {len(variants)} "
                      "configs (each compiles once)")
    res = study.run_study(config, params, images[None], variants, gt=args.gt, frame_names=frames.names,
                          repeats=args.repeats, log=err_console.print, original_size_wh=frames.original_size_wh,
                          mode=args.mode,
                          eval_kwargs={"depth_scale": args.depth_scale, "pose_convention": args.pose_convention})
    res.update(title=f"{pathlib.Path(args.images[0]).name if args.images else 'samples'} ({n} frames)",
               random_weights=random_weights, checkpoint=args.checkpoint)
    from httm_jax.io.jsonfile import write_json

    write_json(res, out, what="study")
    png = study.plot_pareto([res], out.with_suffix(".png"), error=args.error) if not args.no_plot else None
    _print_table(out_console, res)
    out_console.print(f"wrote {out}" + (f" and {png}" if png else ""))
    if random_weights:
        out_console.print("[yellow]random weights: errors say nothing about a trained model (pass --checkpoint).[/]")
    return EXIT_OK


def _print_table(console, res) -> None:
    from rich.table import Table

    table = Table(title="httm-vggt study: relative error vs dense (lower is better)")
    for col in ("config", "depth", "points", "pose_enc", "GFLOP", "attention ms"):
        table.add_column(col, justify="right" if col != "config" else "left")
    d = res["dense"]
    table.add_row("dense", "0", "0", "0", f"{d['flops']['total'] / 1e9:.3g}", f"{d['attention_time']['total_s'] * 1e3:.1f}")
    for r in res["rows"]:
        e = r["error"]
        table.add_row(r["name"], f"{e['depth']:.4g}", f"{e['points']:.4g}", f"{e['pose_enc']:.4g}",
                      f"{r['flops']['total'] / 1e9:.3g}", f"{r['attention_time']['total_s'] * 1e3:.1f}")
    console.print(table)
    for opt, entry in res["summary"]["options"].items():
        best = entry.get("cheapest_matching_paper")
        if best:
            console.print(f"{opt}: cheapest config matching the paper setting's errors: {best['name']} "
                          f"({best['flops_vs_paper']:.2f}x its attention FLOPs)")
