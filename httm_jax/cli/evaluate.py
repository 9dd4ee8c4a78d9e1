"""`httm-vggt eval`: a reconstruction against a ground truth (Sim(3) Chamfer and camera errors, or the
FastVGGT protocol's Acc / Comp / NC)."""

from __future__ import annotations

import argparse
import warnings

from httm_jax.cli.common import EXIT_OK, CLIError, consoles, doc_from, warn_console


def add_parser(sub) -> None:
    from httm_jax.eval import evaluation

    e = sub.add_parser(
        "eval", help="score a reconstruction: Chamfer accuracy/completeness after Sim(3), RRA/RTA/AUC@30",
        description="Evaluate PRED (a reconstruct output folder or its predictions.npz) against GT.\n\n"
                    + doc_from(evaluation, "GT is one of"),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    e.add_argument("pred", metavar="PRED")
    e.add_argument("gt", metavar="GT")
    e.add_argument("--align", choices=("sim3", "se3", "none"), default="sim3",
                   help="alignment of the prediction onto the ground truth before Chamfer (default sim3)")
    e.add_argument("--points", choices=("depth", "pointmap"), default="depth",
                   help="predicted points: depth + cameras (default) or the point head")
    e.add_argument("--conf-threshold", type=float, default=0.0, metavar="P",
                   help="ignore the P%% least confident predicted pixels (default 0: none)")
    e.add_argument("--max-points", type=int, default=200_000, metavar="N",
                   help="subsample to N corresponding points (0: all; default 200000)")
    e.add_argument("--depth-scale", type=float, default=1000.0,
                   help="16-bit depth PNG value per metre (default 1000: millimetres)")
    e.add_argument("--pose-convention", choices=("opencv", "opengl"), default="opencv",
                   help="camera axes of the GT camera-to-world poses (NRGBD: opengl)")
    e.add_argument("--protocol", choices=evaluation.PROTOCOLS, default="sim3",
                   help="sim3: Chamfer after a Sim(3) fit (default); fastvggt: the HTTM paper's table metric "
                        "(Acc / Comp / NC, mean and median; needs httm-jax[eval])")
    e.add_argument("--json", metavar="FILE", help="also write the metrics as JSON")
    e.add_argument("--force", action="store_true", help="replace an existing --json file written by eval")
    e.add_argument("--quiet", action="store_true", help="no progress output (warnings are still printed)")
    e.set_defaults(func=run)


def run(args) -> int:
    out_console, err_console = consoles(args.quiet)
    from rich.table import Table

    from httm_jax.eval.evaluation import evaluate, non_finite_metrics

    if args.max_points < 0:
        raise CLIError(f"--max-points {args.max_points} must be >= 0 (0: all points)")
    if args.protocol == "fastvggt" and (args.align != "sim3" or args.max_points != 200_000):
        raise CLIError("--align and --max-points belong to the sim3 protocol: --protocol fastvggt shifts z, "
                       "scales, runs ICP and caps each cloud at 999,999 points itself")
    if args.json:
        from httm_jax.safety import check_output_file

        check_output_file(args.json, force=args.force, inputs=[args.pred, args.gt], option="--json")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            res = evaluate(args.pred, args.gt, align=args.align, points=args.points,
                           conf_threshold=args.conf_threshold, max_points=args.max_points or None,
                           depth_scale=args.depth_scale, pose_convention=args.pose_convention,
                           protocol=args.protocol)
        except ImportError as e:
            from httm_jax.io import MissingExtraError

            raise MissingExtraError(str(e)) from None
    for w in caught:
        warn_console().print(f"[yellow]warning:[/] {w.message}")
    how = (f"align={args.align} (Sim(3) protocol)" if args.protocol == "sim3" else
           "FastVGGT protocol: median-z shift + scale, central 224x224, ICP 0.1")
    bad = non_finite_metrics(res)
    if bad:
        raise CLIError(f"the metrics {', '.join(bad)} are not finite (NaN/Inf): the prediction or the ground truth "
                       "holds degenerate values there; nothing is reported or written")
    table = Table(title="httm-vggt eval",
                  caption=f"{res['num_frames']} frames, {int(res['num_points']):,} points, {how}")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for k, v in res.items():
        if k in ("num_frames", "num_points", "num_pairs", "protocol"):
            continue
        table.add_row(k, f"{v:.4f}" if isinstance(v, float) else str(v))
    out_console.print(table)
    if args.json:
        from httm_jax.io.jsonfile import write_json

        out_console.print(f"wrote {write_json(res, args.json, what='eval')}")
    return EXIT_OK
