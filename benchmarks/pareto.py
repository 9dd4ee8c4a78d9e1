"""Error against attention cost of merge settings on the bundled scenes: a thin call of httm_jax.eval.study.

For each model (the tiny golden weights of tests/fixtures; the VGGT-1B architecture with RANDOM weights at a
reduced resolution) and scene (kitchen 25 frames, llff_fern 20, room 8; --frames caps them), one dense
reference and every grid point x option set (`httm_jax.eval.study.grid_variants`); writes the JSON of all studies
and a Pareto plot (relative world-point error against global-attention GFLOP) beside it.

    python3 benchmarks/pareto.py --models tiny --scenes room --grid q=0.15,0.2 kv=0.25,0.3
    python3 benchmarks/pareto.py --options paper dst_ratio=0.5 proportional_attention=1 schedule=ramp_up
"""

from __future__ import annotations

import argparse
import dataclasses
import time

from httm_jax.io.jsonfile import write_json
from httm_jax.ops.config import HTTMConfig

try:
    from benchmarks._common import RESULTS, machine, setup_jax
    from benchmarks.fidelity import SCENES, load_frames, load_model
except ImportError:  # run as a script: benchmarks/ is sys.path[0]
    from _common import RESULTS, machine, setup_jax
    from fidelity import SCENES, load_frames, load_model


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", nargs="+", default=["tiny", "1b-random"], choices=["tiny", "1b-random"])
    ap.add_argument("--scenes", nargs="+", default=list(SCENES), choices=list(SCENES))
    ap.add_argument("--frames", type=int, default=None, help="cap the frames per scene (all models)")
    ap.add_argument("--frames-1b", type=int, default=8, help="cap the frames per scene of the 1B model")
    ap.add_argument("--grid", nargs="+", default=["q=0.1,0.15,0.2", "kv=0.2,0.25,0.3"])
    ap.add_argument("--options", nargs="+", default=["paper", "dst_ratio=0.5", "proportional_attention=1",
                                                     "schedule=ramp_up", "schedule=ramp_down"])
    ap.add_argument("--points", nargs="+", default=None, metavar="Q/KV",
                    help="paper-option grid points as q/kv pairs (instead of the --grid product), e.g. 0.2/0.3 0.15/0.25")
    ap.add_argument("--tiny-width", type=int, default=252)
    ap.add_argument("--width", type=int, default=168, help="image width for the VGGT-1B model")
    ap.add_argument("--height", type=int, default=None, help="centre-crop every frame to this height")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--error", default="depth", choices=["depth", "points", "pose_enc"])
    ap.add_argument("--full-grid", action="store_true",
                    help="run every option set on the whole grid (default: the grid for the paper options only, "
                         "the other option sets at the paper setting q 0.2 / kv 0.3: equal kept tokens)")
    ap.add_argument("--base", default="paper",
                    help="HTTMConfig fields of the paper setting itself, e.g. spatial_block=48 (merge block sizes "
                         "that fit a reduced resolution; the option sets apply on top of it)")
    ap.add_argument("--grid-options", nargs="*", default=[],
                    help="option sets (from --options) that also run on the whole grid, not only at q 0.2 / kv 0.3")
    ap.add_argument("--no-tile-1b", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--out", default=str(RESULTS / "pareto.json"))
    args = ap.parse_args(argv)
    setup_jax("highest")

    from httm_jax.eval import study

    grid = study.parse_grid(args.grid)
    option_sets = [study.parse_options(o) for o in args.options]
    on_grid = [study.parse_options(o) for o in args.grid_options]
    base_merge = HTTMConfig(**study.parse_options(args.base))
    studies = []
    for model_name in args.models:
        cfg, params, width = load_model(model_name, argparse.Namespace(tiny_width=args.tiny_width, width=args.width))
        # the point head is left out (its compile dominates on CPU): points = depth unprojected with the cameras
        cfg = dataclasses.replace(cfg, enable_track=False, enable_point=False)
        for scene in args.scenes:
            n = min(SCENES[scene], args.frames or SCENES[scene])
            if model_name != "tiny":
                n = min(n, args.frames_1b)
            images = load_frames(scene, n, width)
            if args.height:
                top = max((images.shape[1] - args.height) // 2, 0)
                images = images[:, top:top + args.height]
            print(f"\n== {model_name} / {scene}: {n} frames {images.shape[1]}x{images.shape[2]}")
            if args.full_grid:
                variants = study.grid_variants(cfg, grid, option_sets, base=base_merge)
            else:
                base = [o for o in option_sets if not o]
                others = [o for o in option_sets if o and o not in on_grid]
                if args.points:
                    pairs = [tuple(float(x) for x in p.split("/")) for p in args.points]
                    paper = [v for q, kv in pairs
                             for v in study.grid_variants(cfg, {"q": [q], "kv": [kv]}, [{}] + on_grid, base=base_merge)]
                else:
                    paper = study.grid_variants(cfg, grid, (base or [{}]) + on_grid, base=base_merge)
                variants = (paper + study.grid_variants(cfg, {"q": [study.PAPER[0]], "kv": [study.PAPER[1]]}, others,
                                                        base=base_merge))
            t0 = time.perf_counter()
            res = study.run_study(cfg, params, images[None], variants, repeats=args.repeats)
            res.update(model=model_name, scene=scene, width=int(images.shape[2]), wall_s=time.perf_counter() - t0,
                       base_merge=dataclasses.asdict(base_merge),
                       title=f"{model_name} / {scene} ({n} frames, {images.shape[1]}x{images.shape[2]})")
            studies.append(res)
            write_json({"benchmark": "pareto", "machine": machine(), "args": vars(args),
                        "studies": studies}, args.out)
    path = write_json({"benchmark": "pareto", "machine": machine(), "args": vars(args), "studies": studies},
                      args.out)
    print(f"wrote {path}")
    print(f"wrote {study.plot_pareto(studies, path.with_suffix('.png'), error=args.error)}")


if __name__ == "__main__":
    main()
