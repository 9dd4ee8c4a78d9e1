"""`httm-vggt eval-dataset`: the HTTM paper's 7-Scenes / NRGBD / ScanNet tables (FastVGGT's protocols) and
camera-pose metrics, several methods, resumable (httm_jax.eval.runner)."""

from __future__ import annotations

import argparse

from httm_jax.cli.common import EXIT_OK, CLIError, add_devices, add_seed, consoles, doc_from, refuse_unused_options
from httm_jax.ops.config import MERGE_NAMES

HTTM_OPTIONS = {"--q": 0.2, "--kv": 0.3}          # HTTM's kept fractions (and their defaults): httm rows only


def add_parser(sub) -> None:
    from httm_jax.eval import datasets, results, scannet

    ed = sub.add_parser(
        "eval-dataset", help="the paper's 7-Scenes / NRGBD / ScanNet tables (FastVGGT's protocols): Acc, Comp, "
                             "NC, Chamfer, camera poses",
        description="Run the model on every test scene of ROOT and score it with FastVGGT's protocol (the "
                    "HTTM paper's table); resumable, several methods in one table. Needs httm-jax[eval].\n\n"
                    + doc_from(datasets, "Layouts") + "\nScanNet " + doc_from(scannet, "Layout (").split("Scenes (")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter)
    ed.add_argument("dataset", choices=results.DATASETS)
    ed.add_argument("--root", required=True, metavar="DIR", help="the dataset folder (layout above)")
    ed.add_argument("--checkpoint", required=True, metavar="NAME_OR_PATH",
                    help="converted checkpoint (the paper: facebook/VGGT_tracker_fixed)")
    ed.add_argument("--kf", type=int, default=10, help="keyframe stride (default 10; the appendix: 3)")
    ed.add_argument("--method", nargs="+", choices=MERGE_NAMES, default=["httm"],
                    help="one or more methods, each a row of the table (default httm)")
    ed.add_argument("--q", type=float, default=HTTM_OPTIONS["--q"], help="HTTM kept query fraction (default 0.2)")
    ed.add_argument("--kv", type=float, default=HTTM_OPTIONS["--kv"], help="HTTM kept key fraction (default 0.3)")
    ed.add_argument("--scenes", nargs="+", metavar="NAME",
                    help="only these scenes (7-Scenes: chess or chess/seq-03; NRGBD, ScanNet: folder names)")
    ed.add_argument("--out", required=True, metavar="DIR",
                    help="results folder (new, empty, or an earlier eval-dataset folder: resumed)")
    ed.add_argument("--dtype", choices=("auto", "float32", "bfloat16"), default="auto",
                    help="auto: bfloat16 on a GPU (as the protocol), float32 on CPU")
    ed.add_argument("--offload-kept-layers", action="store_true",
                    help="keep the aggregator layers the heads read in host memory (the same numbers, more frames "
                         "on one device: e.g. HTTM rows that one GPU does not hold and --devices may not split)")
    add_seed(ed, help="seed of the protocol's point subsampling (>= 0)")
    ed.add_argument("--max-points", type=int, default=999_999, metavar="N",
                    help="cap of each cloud, drawn with --seed (the protocol's: 999999; lower only for a quick "
                         "look: the numbers are then not the protocol's; 0: no cap)")
    add_devices(ed)
    ed.add_argument("--force", action="store_true", help="recompute scenes already in --out")
    ed.add_argument("--quiet", action="store_true")
    _add_scannet_arguments(ed)
    ed.set_defaults(func=run)


def run(args) -> int:
    import sys

    out_console, err_console = consoles(args.quiet)
    from httm_jax.eval import results, runner
    from httm_jax.io import MissingExtraError
    from httm_jax.safety import OutputWriteError

    if args.max_points < 0:
        raise CLIError(f"--max-points {args.max_points} must be >= 0 (0: no cap)")
    refuse_unused_options(args, HTTM_OPTIONS, "--method httm", "httm" in args.method)

    try:
        res = runner.run(args.dataset, args.root, args.checkpoint, out=args.out, kf=args.kf,
                         methods=args.method, q=args.q, kv=args.kv, scenes=args.scenes, dtype=args.dtype,
                         seed=args.seed, force=args.force, max_points=args.max_points or None,
                         log=err_console.print, devices=args.devices,
                         offload_kept_layers=args.offload_kept_layers, **_scannet_kwargs(args))
    except ImportError as e:
        raise MissingExtraError(str(e)) from None
    except KeyboardInterrupt as e:                     # one line: what stays in --out (the runner's note)
        print(f"httm-vggt eval-dataset: interrupted; {_kept(e) or 'nothing was written'}", file=sys.stderr)
        return 130
    except OutputWriteError as e:                      # a full disk: its cause, the path, what stays in --out
        if not _kept(e):
            raise
        raise CLIError(f"{e.strerror}; {_kept(e)}") from None
    out_console.print(results.table_markdown(res["runs"]), markup=False, soft_wrap=True)
    out_console.print(f"wrote {res['out']}/results.json and table.md")
    return EXIT_OK


def _kept(exc: BaseException) -> str:
    """The note httm_jax.eval.runner.run adds to a stop or a failed write: the scene rows kept in --out."""
    return "; ".join(getattr(exc, "__notes__", ()))


def _add_scannet_arguments(parser) -> None:
    """The options of `httm-vggt eval-dataset scannet`."""
    from httm_jax.eval import scannet

    g = parser.add_argument_group("scannet (FastVGGT's ScanNet protocol)")
    g.add_argument("--gt-mesh", metavar="DIR",
                   help=f"ScanNet's scans folder: <scene>/<scene>{scannet.MESH_SUFFIX} (scannet only, required there)")
    g.add_argument("--frames", type=int, default=scannet.DEFAULT_FRAMES, metavar="N",
                   help=f"keyframes per scene (FastVGGT's --input_frame; the paper's table: 500 and 1000; default "
                        f"{scannet.DEFAULT_FRAMES})")
    g.add_argument("--num-scenes", type=int, default=scannet.DEFAULT_NUM_SCENES, metavar="N",
                   help=f"scenes sampled from --root, every (n // N)-th (default {scannet.DEFAULT_NUM_SCENES})")
    g.add_argument("--min-scene-frames", type=int, default=None, metavar="N",
                   help="sample only among scenes with at least N colour images (default: all scenes)")
    g.add_argument("--depth-conf", type=float, default=scannet.DEPTH_CONF, metavar="C",
                   help=f"confidence threshold of the predicted depth in the ScanNet Chamfer distance (default "
                        f"{scannet.DEPTH_CONF:g}, FastVGGT's --depth_conf_thresh)")


def _scannet_kwargs(args) -> dict:
    """The keyword arguments of httm_jax.eval.runner.run from the ScanNet options."""
    return {"gt_mesh": args.gt_mesh, "frames": args.frames, "num_scenes": args.num_scenes,
            "min_scene_frames": args.min_scene_frames, "depth_conf": args.depth_conf}
