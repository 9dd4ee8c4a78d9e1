"""`httm-vggt`: reconstruct a folder of frames with VGGT (+ HTTM), evaluate a reconstruction, benchmark.

    httm-vggt reconstruct [IMAGES_DIR | FILES ...] --out DIR [--checkpoint CKPT] [--merge httm|fastvggt|none]
    httm-vggt reconstruct clip.mp4 --out DIR --fps 2 [--max-frames N] [--colmap] [--glb]
    httm-vggt reconstruct IMAGES_DIR --out DIR --checkpoint CKPT --colmap --nerfstudio --ba [--shared-camera]
    httm-vggt view DIR
    httm-vggt eval PRED GT [--protocol sim3|fastvggt]
    httm-vggt eval-dataset {7scenes,nrgbd} --root DIR --checkpoint CKPT --out DIR [--method dense fastvggt httm]
    httm-vggt bench [--frames 8,16,32]
    httm-vggt study FRAMES_DIR [--checkpoint CKPT] --grid q=0.1,0.15,0.2 kv=0.2,0.25,0.3 [--options ...]

`reconstruct` without images uses the sample frames bundled in the package; without --checkpoint it runs the
VGGT-1B architecture with random weights (the geometry is meaningless, the timings are real).
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import time
import warnings
from typing import Callable, Optional, Sequence

EXIT_OK, EXIT_ERROR, EXIT_USAGE = 0, 1, 2
MERGES = ("httm", "fastvggt", "none")
DTYPES = ("float32", "bfloat16")


class CLIError(Exception):
    """A user-facing error: printed as one message, exit code 1."""


# ---------------------------------------------------------------- output helpers

def _consoles(quiet: bool):
    """(stdout console, stderr console for progress: silent with --quiet)."""
    from rich.console import Console

    return Console(file=sys.stdout, highlight=False), Console(file=sys.stderr, highlight=False, quiet=quiet)


def _warn_console():
    """The stderr console of warnings: --quiet drops progress, never a warning."""
    from rich.console import Console

    return Console(file=sys.stderr, highlight=False)


class _Stages:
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
            _warn_console().print(msg)
        else:
            self._progress.console.print(msg)

    def detail(self, text: str) -> None:
        """Show `text` as the current stage's description (progress inside a long stage)."""
        self._progress.update(self._task, description=text)


def _detail_progress(st: _Stages, label: str) -> Callable[[str, int, int], None]:
    """on_step of a stage without compile / run phases (bundle adjustment, export): each step in the bar."""
    return lambda stage, done, total: st.detail(f"{label} {done}/{total}: {stage}")


class _StepProgress:
    """on_step / on_compiled of pipeline.reconstruct: ends the compile stage and starts the inference one, shows
    each step in the bar, logs once an ETA after the first DPT chunk (its time times the chunks left), and
    records each run's wall time (a run ends at its last step) in `runs`."""

    def __init__(self, st: _Stages, compile_name: str, label: str, runs: list):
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


# ---------------------------------------------------------------- reconstruct

def _load_model(args, log):
    """-> (config, params, random_weights: bool), from --checkpoint or random (hidden --config: architecture)."""
    from httm_jax.models.vggt import VGGTConfig

    overrides = dict(enable_track=False, dtype=args.dtype)
    if args.frames_chunk is not None:
        overrides["dpt_frames_chunk"] = args.frames_chunk
    if args.checkpoint:
        ckpt = args.checkpoint
        resolved = getattr(args, "checkpoint_resolved", None) or _resolve_checkpoint(args)
        from httm_jax.weights import hub

        try:
            model, params = hub.load_resolved(resolved, dtype=None, progress=False, on_note=log)
        except FileNotFoundError as e:
            raise CLIError(f"cannot load checkpoint {ckpt}: {e}") from None
        except (ValueError, KeyError, TypeError) as e:
            raise CLIError(f"checkpoint {ckpt} does not match its config (or is not a checkpoint written by "
                           f"httm-vggt-convert):\n{e}") from None
        config = dataclasses.replace(model.config, **overrides)
        if args.config:
            want = VGGTConfig.from_reference_json(args.config, **overrides)
            if dataclasses.replace(want, merge=None) != dataclasses.replace(config, merge=None):
                raise CLIError(f"--config {args.config} does not match the config stored in checkpoint {ckpt}")
        if getattr(args, "ba", False):
            from httm_jax.run.pipeline import require_track_head

            require_track_head(params)                      # before inference, not after it
        else:
            params = _drop_track(params)
        return config, params, False

    config = (VGGTConfig.from_reference_json(args.config, **overrides) if args.config
              else VGGTConfig(**overrides))
    from httm_jax.models.vggt import random_params

    arch = "VGGT-1B" if not args.config else f"the architecture of {args.config}"
    log(f"[bold yellow]No --checkpoint: running {arch} with RANDOM weights.[/] Depth, cameras and points "
        "are meaningless; the timings are real. Convert the released weights with httm-vggt-convert and pass "
        "--checkpoint for real reconstructions.")
    # --ba: the track head too (the forward pass still runs without it)
    init_cfg = dataclasses.replace(config, enable_track=True) if getattr(args, "ba", False) else config
    return config, random_params(init_cfg, seed=args.seed), True


def _checkpoint_is_local(name: str) -> bool:
    from httm_jax.weights import hub

    return hub.parse_name(name).kind == "local"


def _resolve_checkpoint(args):
    """--checkpoint (a hub repo id, a converted folder, a torch file) -> httm_jax.weights.hub.Resolved: downloaded and
    converted once into the cache, with huggingface_hub's bar and a conversion bar unless --quiet."""
    from httm_jax.weights.convert import ConfigError
    from httm_jax.weights import hub

    try:
        return hub.resolve(args.checkpoint, progress=not getattr(args, "quiet", False))
    except FileNotFoundError as e:
        raise CLIError(f"checkpoint not found: {e}") from None
    except (hub.HubError, ConfigError) as e:
        raise CLIError(f"--checkpoint {args.checkpoint}: {e}") from None


def _drop_track(params):
    inner = params.get("params", params) if hasattr(params, "get") else params
    if hasattr(inner, "items") and "track_head" in inner:
        inner = {k: v for k, v in inner.items() if k != "track_head"}
        return {"params": inner} if "params" in params else inner
    return params


def cmd_reconstruct(args) -> int:
    out_console, err_console = _consoles(args.quiet)
    from httm_jax.run import pipeline
    from httm_jax.ops.config import merge_config
    from httm_jax.io.export import check_output_dir

    if not 0.0 <= args.conf_threshold < 100.0:
        raise CLIError(f"--conf-threshold {args.conf_threshold} must be a percentile in [0, 100)")
    if args.frames_chunk is not None and args.frames_chunk < 1:
        raise CLIError(f"--frames-chunk {args.frames_chunk} must be >= 1")
    if args.max_points < 1:
        raise CLIError(f"--max-points {args.max_points} must be >= 1")
    if args.glb:
        from httm_jax.io import require

        require("trimesh", "glb", "--glb")                 # a missing extra fails before any work
    ba_config = _ba_config(args, pipeline)
    if args.images and any(pathlib.Path(p).suffix.lower() in _video_extensions() for p in args.images):
        from httm_jax.io import require

        require("av", "video", "video input")
        paths = [pathlib.Path(p) for p in args.images]
    else:
        paths, _ = pipeline.collect_image_paths(args.images)  # bad inputs fail before the progress bar
    local_ckpt = args.checkpoint and _checkpoint_is_local(args.checkpoint)
    inputs = [*args.images, *paths, *([args.checkpoint] if local_ckpt else [])]
    check_output_dir(args.out, force=args.force, inputs=inputs)     # before any work: see httm_jax.safety
    if args.checkpoint:                                 # download / convert before the stage bar starts
        args.checkpoint_resolved = _resolve_checkpoint(args)

    stages = ["preprocess", "load model", "compile", "inference"]
    if args.compare and args.merge != "none":
        stages += ["compile (dense)", "inference (dense)"]
    stages += ["bundle adjustment"] * (ba_config is not None) + ["export"]
    with _Stages(stages, err_console) as st:
        frames = st.run("preprocess", pipeline.load_frames, args.images, mode=args.mode, fps=args.fps,
                        max_frames=args.max_frames, warn=lambda m: st.warn(f"[yellow]warning:[/] {m}"))
        n = len(frames.names)
        if frames.bundled:
            st.log(f"No images given: using the {n} bundled sample frames in {pipeline.sample_frames_dir()} "
                   "(kitchen scene, Mip-NeRF 360).")
        if frames.source:
            st.log(f"{frames.source}: {n} frame(s) sampled at {args.fps or 2.0:g} fps "
                   f"(t = {frames.times_s[0]:.2f} .. {frames.times_s[-1]:.2f} s)")
        config, params, random_weights = st.run("load model", _load_model, args, st.log)
        merged_cfg = dataclasses.replace(config, merge=merge_config("dense" if args.merge == "none" else args.merge))
        if args.merge == "httm" and n < merged_cfg.merge.temporal_block:
            st.log(f"note: {n} frame(s) < HTTM temporal block {merged_cfg.merge.temporal_block}: "
                   "the block is clipped to the sequence.")
        comparing = args.compare and args.merge != "none"
        runs: dict[str, list[float]] = {"merged": [], "dense": []}

        def _reconstruct(cfg, key, n_runs):
            """pipeline.reconstruct with the bar: a sequence longer than one DPT chunk runs in steps, so that the
            bar says where inference is and the first chunk gives an ETA (pipeline.runs_in_steps)."""
            suffix = "" if key == "merged" else " (dense)"
            progress = _StepProgress(st, "compile" + suffix, "inference" + suffix, runs[key])
            rec = pipeline.reconstruct(frames, cfg, params, mode=args.mode, runs=n_runs, on_step=progress,
                                       on_compiled=progress.compiled)
            progress.finish()
            return rec

        # With --compare each variant runs twice and the faster run counts (the first run of an executable
        # can carry one-time costs); the first merged run's outputs are the ones written.
        recon = _reconstruct(merged_cfg, "merged", 1 + comparing)
        if comparing:
            _reconstruct(dataclasses.replace(config, merge=None), "dense", 2)
        meta = {
            "merge": args.merge, "merge_config": merged_cfg.to_dict()["merge"], "dtype": args.dtype,
            "mode": args.mode, "checkpoint": args.checkpoint, "random_weights": random_weights,
            "num_frames": n, "image_size_hw": list(frames.images.shape[1:3]),
            "conf_threshold_percentile": args.conf_threshold,
            "timings_s": dict(st.times), "inference_runs_s": runs,
        }
        if frames.source:
            meta["video"] = {"path": frames.source, "fps": args.fps or 2.0, "max_frames": args.max_frames}
        sparse = None
        if ba_config is not None:
            sparse, meta["bundle_adjustment"] = st.run("bundle adjustment", pipeline.bundle_adjust, recon,
                                                       merged_cfg, params, ba_config,
                                                       on_step=_detail_progress(st, "bundle adjustment"))
            st.log(pipeline.describe_bundle_adjustment(meta["bundle_adjustment"]))
        info = st.run("export", recon.save, args.out, conf_threshold=args.conf_threshold,
                      max_points=args.max_points, force=args.force, preview=not args.no_preview,
                      colmap=args.colmap, glb=args.glb, nerfstudio=args.nerfstudio, camera_model=args.camera_model,
                      shared_camera=args.shared_camera, sparse=sparse, meta=meta, inputs=inputs,
                      on_step=_detail_progress(st, "export"))
        for note in info.get("warnings", []):
            st.warn(f"[bold red]WARNING:[/] {note}")
        info["bundle_adjustment"] = meta.get("bundle_adjustment")

    _print_summary(out_console, args, st.times, runs, info, n, frames.images.shape[1:3], random_weights)
    return EXIT_OK


def _ba_config(args, pipeline):
    """--ba and its settings -> pipeline.BundleAdjustConfig (None without --ba); checked before any work."""
    if (args.shared_camera or args.camera_model != "PINHOLE") and not (args.colmap or args.nerfstudio):
        raise CLIError("--camera-model / --shared-camera shape the --colmap / --nerfstudio cameras: add one of them")
    if not args.ba:
        if args.ba_refine_focal:
            raise CLIError("--ba-refine-focal needs --ba")
        return None
    if not (args.colmap or args.nerfstudio):
        raise CLIError("--ba refines the cameras of the COLMAP / nerfstudio export: add --colmap and/or "
                       "--nerfstudio")
    from httm_jax.io import require

    require("pycolmap", "colmap", "--ba")
    try:
        return pipeline.BundleAdjustConfig(
            query_frames=args.ba_query_frames, query_points=args.ba_query_points,
            query_method=args.ba_query_method, vis_thresh=args.ba_vis_thresh, conf_thresh=args.ba_conf_thresh,
            max_reproj_error=args.ba_max_error, refine_focal_length=args.ba_refine_focal,
            camera_model=args.camera_model, shared_camera=args.shared_camera)
    except ValueError as e:
        raise CLIError(f"--ba: {e}") from None


def _video_extensions():
    from httm_jax.io.video import VIDEO_EXTENSIONS

    return VIDEO_EXTENSIONS


def cmd_view(args) -> int:
    out_console, _ = _consoles(args.quiet)
    from httm_jax.io.viewer import write_viewer

    from httm_jax.run.pipeline import Reconstruction

    recon = pathlib.Path(args.recon)
    if not recon.exists():
        raise CLIError(f"no reconstruction at {args.recon}: pass a folder written by `httm-vggt reconstruct`")
    out = pathlib.Path(args.out) if args.out else recon / "viewer.html"
    if args.max_points < 1:
        raise CLIError(f"--max-points {args.max_points} must be >= 1")
    from httm_jax import safety

    safety.check_output_file(out, force=args.force, inputs=[recon, recon / "predictions.npz"], option="--out")
    info = write_viewer(Reconstruction.load(recon), out, max_points=args.max_points,
                        title=recon.resolve().name, inputs=[recon, recon / "predictions.npz"], force=args.force)
    out_console.print(f"wrote {out} ({info['num_points']:,} points, {info['num_frames']} cameras, "
                      f"{info['bytes'] / 1e6:.1f} MB; self-contained, no network needed)")
    if args.open:
        import webbrowser

        webbrowser.open(out.resolve().as_uri())
    else:
        out_console.print(f"open it in a browser: {out.resolve().as_uri()}")
    return EXIT_OK


def _print_summary(console, args, times, runs, info, n_frames, hw, random_weights) -> None:
    from rich.table import Table

    table = Table(title="httm-vggt reconstruct",
                  caption=f"{n_frames} frame(s) at {hw[0]}x{hw[1]}, merge={args.merge}, dtype={args.dtype}")
    table.add_column("stage")
    table.add_column("time (s)", justify="right")
    for name, t in times.items():
        table.add_row(name, f"{t:.2f}")
    table.add_row("total", f"{sum(times.values()):.2f}", style="bold")
    console.print(table)
    if runs["dense"]:
        t_dense, t_merged = min(runs["dense"]), min(runs["merged"])
        console.print(f"speed-up of {args.merge} over dense attention: [bold]{t_dense / max(t_merged, 1e-9):.2f}x[/] "
                      f"({t_dense:.2f} s -> {t_merged:.2f} s per forward pass, best of 2, compile excluded)")
    elif args.compare:
        console.print("--compare: --merge none is the dense baseline itself; nothing to compare.")
    console.print(f"wrote {', '.join(info['files'])} ({info['num_points']:,} points) to {args.out}")
    if info.get("bundle_adjustment"):
        from httm_jax.run.pipeline import describe_bundle_adjustment

        console.print(describe_bundle_adjustment(info["bundle_adjustment"]))
    if random_weights:
        console.print("[yellow]random weights: the geometry above is meaningless (pass --checkpoint).[/]")


# ---------------------------------------------------------------- eval

def cmd_eval(args) -> int:
    out_console, err_console = _consoles(args.quiet)
    from rich.table import Table

    from httm_jax.eval.evaluation import evaluate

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
        _warn_console().print(f"[yellow]warning:[/] {w.message}")
    how = (f"align={args.align} (Sim(3) protocol)" if args.protocol == "sim3" else
           "FastVGGT protocol: median-z shift + scale, central 224x224, ICP 0.1")
    from httm_jax.eval.evaluation import non_finite_metrics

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


# ---------------------------------------------------------------- eval-dataset

def cmd_eval_dataset(args) -> int:
    out_console, err_console = _consoles(args.quiet)
    from httm_jax.eval import runner as eval_dataset
    from httm_jax.io import MissingExtraError

    if args.max_points < 0:
        raise CLIError(f"--max-points {args.max_points} must be >= 0 (0: no cap)")

    try:
        res = eval_dataset.run(args.dataset, args.root, args.checkpoint, out=args.out, kf=args.kf,
                               methods=args.method, q=args.q, kv=args.kv, scenes=args.scenes, dtype=args.dtype,
                               seed=args.seed, force=args.force, max_points=args.max_points or None,
                               log=err_console.print)
    except ImportError as e:
        raise MissingExtraError(str(e)) from None
    out_console.print(eval_dataset.table_markdown(res["runs"]), markup=False, soft_wrap=True)
    out_console.print(f"wrote {res['out']}/results.json and table.md")
    return EXIT_OK


# ---------------------------------------------------------------- study

def _check_study_args(args) -> None:
    """Refuse, before any work, study options that would do nothing or something else."""
    if args.repeats < 1:
        raise CLIError(f"--repeats {args.repeats} must be >= 1 (timed attention calls per setting)")
    if args.max_frames is not None and args.max_frames < 1:
        raise CLIError(f"--max-frames {args.max_frames} must be >= 1 (leave it out to use every frame)")
    if args.width is not None and (args.width < 14 or args.width % 14):
        raise CLIError(f"--width {args.width} must be a positive multiple of 14 (the patch size)")


def cmd_study(args) -> int:
    out_console, err_console = _consoles(args.quiet)
    import numpy as np

    from httm_jax.eval import study
    from httm_jax.utils.preprocess import load_and_preprocess_images

    grid = study.parse_grid(args.grid)
    option_sets = [study.parse_options(o) for o in args.options]
    out = pathlib.Path(args.out)
    if out.suffix != ".json":
        raise CLIError(f"--out {out} must name a .json file (the Pareto plot is written beside it as .png)")
    _check_study_args(args)
    from httm_jax.safety import check_output_file

    study_inputs = [*args.images, *([args.gt] if args.gt else []), *([args.checkpoint] if args.checkpoint else [])]
    for target in [out] + ([] if args.no_plot else [out.with_suffix(".png")]):
        check_output_file(target, force=args.force, inputs=study_inputs, option="--out")
    if args.gt and args.width is not None:
        raise CLIError("--width rescales the frames, so the ground-truth pixels no longer match: leave out --width "
                       "(or --gt)")
    from httm_jax.run import pipeline

    paths, _ = pipeline.collect_image_paths(args.images)
    if args.max_frames is not None:
        paths = paths[:args.max_frames]
    images = load_and_preprocess_images(paths, mode=args.mode)
    if args.width is not None:
        from PIL import Image

        h = max(14, round(images.shape[1] * args.width / images.shape[2] / 14) * 14)
        images = np.stack([np.asarray(Image.fromarray(np.uint8(np.round(x * 255))).resize(
            (args.width, h), Image.BICUBIC), np.float32) / 255.0 for x in images])
    args.frames_chunk = None  # _load_model reads it (the model default)
    config, params, random_weights = _load_model(args, err_console.print)
    if args.no_point_head:
        config = dataclasses.replace(config, enable_point=False)
    variants = study.grid_variants(config, grid, option_sets)
    err_console.print(f"study: {len(paths)} frames {images.shape[1]}x{images.shape[2]}, dense + {len(variants)} "
                      "configs (each compiles once)")
    original_wh = []
    from PIL import Image

    for p in paths:
        with Image.open(p) as im:
            original_wh.append(im.size)
    res = study.run_study(config, params, images[None], variants, gt=args.gt, frame_names=[p.name for p in paths],
                          repeats=args.repeats, log=err_console.print,
                          original_size_wh=np.asarray(original_wh, np.int64), mode=args.mode,
                          eval_kwargs={"depth_scale": args.depth_scale, "pose_convention": args.pose_convention})
    res.update(title=f"{pathlib.Path(args.images[0]).name if args.images else 'samples'} ({len(paths)} frames)",
               random_weights=random_weights, checkpoint=args.checkpoint)
    from httm_jax.io.jsonfile import write_json

    write_json(res, out, what="study")
    png = study.plot_pareto([res], out.with_suffix(".png"), error=args.error) if not args.no_plot else None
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
    out_console.print(table)
    for opt, entry in res["summary"]["options"].items():
        best = entry.get("cheapest_matching_paper")
        if best:
            out_console.print(f"{opt}: cheapest config matching the paper setting's errors: {best['name']} "
                              f"({best['flops_vs_paper']:.2f}x its attention FLOPs)")
    out_console.print(f"wrote {out}" + (f" and {png}" if png else ""))
    if random_weights:
        out_console.print("[yellow]random weights: errors say nothing about a trained model (pass --checkpoint).[/]")
    return EXIT_OK


# ---------------------------------------------------------------- bench

def cmd_bench(args) -> int:
    out_console, _ = _consoles(args.quiet)
    try:
        frames = [int(x) for x in args.frames.split(",") if x.strip()]
    except ValueError:
        raise CLIError(f"--frames {args.frames!r} must be a comma-separated list of integers, e.g. 8,16,32") from None
    if not frames or min(frames) < 1:
        raise CLIError(f"--frames {args.frames!r} must list frame counts >= 1")
    names = {"none": "dense", "dense": "dense", "httm": "httm", "fastvggt": "fastvggt"}
    methods = [m.strip() for m in args.merge.split(",") if m.strip()]
    unknown = [m for m in methods if m not in names]
    if unknown or not methods:
        raise CLIError(f"--merge {args.merge!r}: unknown merge {unknown}; choose from none, httm, fastvggt "
                       "(comma-separated)")
    for name, v in (("height", args.height), ("width", args.width)):
        if v < 14 or v % 14:
            raise CLIError(f"--{name} {v} must be a positive multiple of 14 (the patch size)")
    if args.repeats < 1:
        raise CLIError(f"--repeats {args.repeats} must be >= 1 (timed runs after the compiling one)")
    from httm_jax.run import bench

    result = bench.benchmark(frames, methods=[names[m] for m in methods], height=args.height, width=args.width,
                             dtype=args.dtype, repeats=args.repeats, out=args.json, config=args.config,
                             force=args.force)
    _print_bench_result(out_console, result)
    return EXIT_OK


def _print_bench_result(console, result) -> None:
    from rich.table import Table

    if result is None:
        return
    if isinstance(result, str):
        console.print(result, markup=False)
        return
    if isinstance(result, dict) and "table" in result and isinstance(result["table"], str):
        console.print(result["table"], markup=False)
        return
    rows = result.get("rows") if isinstance(result, dict) else result
    if isinstance(rows, (list, tuple)) and rows and all(isinstance(r, dict) for r in rows):
        cols = list(dict.fromkeys(k for r in rows for k in r))
        table = Table(title="httm-vggt bench")
        for c in cols:
            table.add_column(str(c), justify="right")
        for r in rows:
            table.add_row(*[(f"{r[c]:.4g}" if isinstance(r.get(c), float) else str(r.get(c, ""))) for c in cols])
        console.print(table)
        return
    console.print(repr(result), markup=False)


# ---------------------------------------------------------------- parser

def _eval_epilog() -> str:
    from httm_jax.eval import evaluation

    doc = evaluation.__doc__ or ""
    return doc[doc.index("GT is one of"):] if "GT is one of" in doc else doc


def _dataset_layouts() -> str:
    from httm_jax.eval import datasets

    doc = datasets.__doc__ or ""
    return doc[doc.index("Layouts"):] if "Layouts" in doc else doc


def _seed(text: str) -> int:
    """argparse type of --seed: an integer >= 0 (argparse names the option in its error)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{v} must be >= 0 (a PRNG seed)")
    return v


def build_parser() -> argparse.ArgumentParser:
    from httm_jax import __version__

    parser = argparse.ArgumentParser(prog="httm-vggt", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"httm-vggt {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="{reconstruct,view,eval,eval-dataset,bench,study}")

    r = sub.add_parser(
        "reconstruct", help="reconstruct frames: depth, cameras, points (writes predictions.npz, points.ply, "
                            "cameras.json, preview.png)",
        description="Reconstruct a set of frames with VGGT. Frame 0 (the first file in name order) is the "
                    "reference frame. Without images the bundled sample frames are used; without "
                    "--checkpoint the VGGT-1B architecture runs with random weights.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    r.add_argument("images", nargs="*", metavar="IMAGES_DIR | FILES | VIDEO",
                   help="a folder of frames (read in name order), image files, or one video (.mp4, .mov, ...); "
                        "none: bundled samples")
    r.add_argument("--out", required=True, metavar="DIR", help="output folder (must be empty or new)")
    r.add_argument("--checkpoint", metavar="NAME",
                   help="a hub repo id (facebook/VGGT-1B, ORG/NAME@REVISION to pin; downloaded and converted once, "
                        "then cached), a converted checkpoint folder (httm-vggt-convert) or a .safetensors / .pt "
                        "file")
    r.add_argument("--merge", choices=MERGES, default="httm",
                   help="token merging in global attention: HTTM, FastVGGT, or none (dense)")
    r.add_argument("--dtype", choices=DTYPES, default="float32",
                   help="bfloat16: the official mixed-precision recipe")
    r.add_argument("--mode", choices=("crop", "pad"), default="crop",
                   help="crop: width 518, centre-crop height > 518; pad: longer side 518, pad to 518x518")
    r.add_argument("--conf-threshold", type=float, default=50.0, metavar="P",
                   help="leave the P%% least confident pixels out of points.ply (and the --colmap/--glb points)")
    r.add_argument("--frames-chunk", type=int, default=None, metavar="N",
                   help="frames per DPT-head chunk (lower: less memory; default: the model's, 8)")
    r.add_argument("--compare", action="store_true",
                   help="also run dense attention and report the speed-up of --merge over it (best of 2 runs each)")
    r.add_argument("--force", action="store_true", help="replace a non-empty --out folder")
    r.add_argument("--max-points", type=int, default=2_000_000, metavar="N",
                   help="subsample points.ply to at most N points")
    r.add_argument("--no-preview", action="store_true", help="skip preview.png")
    r.add_argument("--colmap", action="store_true",
                   help="also write a COLMAP sparse model at the original image resolution: "
                        "sparse/0/{cameras,images,points3D}.bin + images/")
    r.add_argument("--glb", action="store_true",
                   help="also write scene.glb: coloured points + camera frustums (needs httm-jax[glb])")
    r.add_argument("--nerfstudio", action="store_true",
                   help="also write transforms.json + sparse_pc.ply + images/ (nerfstudio / splatfacto)")
    r.add_argument("--camera-model", choices=("PINHOLE", "SIMPLE_PINHOLE"), default="PINHOLE",
                   help="camera model of --colmap / --nerfstudio (SIMPLE_PINHOLE: one focal length)")
    r.add_argument("--shared-camera", action="store_true",
                   help="--colmap / --nerfstudio: one camera for all frames (the mean; frames of one size)")
    r.add_argument("--ba", action="store_true",
                   help="bundle-adjust the --colmap / --nerfstudio cameras with the model's own tracks "
                        "(needs the checkpoint's track head and httm-jax[colmap])")
    r.add_argument("--ba-query-frames", type=int, default=3, metavar="N",
                   help="--ba: frames whose pixels are tracked (one aggregator + track-head pass each)")
    r.add_argument("--ba-query-points", type=int, default=1024, metavar="N", help="--ba: pixels per query frame")
    r.add_argument("--ba-query-method", choices=("grid", "keypoints"), default="grid",
                   help="--ba: query pixels on a grid or at image corners")
    r.add_argument("--ba-vis-thresh", type=float, default=0.2, metavar="V",
                   help="--ba: the track head's visibility an observation needs")
    r.add_argument("--ba-conf-thresh", type=float, default=0.2, metavar="C",
                   help="--ba: the track head's confidence an observation needs")
    r.add_argument("--ba-max-error", type=float, default=8.0, metavar="PX",
                   help="--ba: drop observations reprojecting farther than PX original pixels")
    r.add_argument("--ba-refine-focal", action="store_true",
                   help="--ba: refine the focal lengths too (weakly constrained on short baselines)")
    r.add_argument("--fps", type=float, default=None,
                   help="video input: frames sampled per second (default 2; needs httm-jax[video])")
    r.add_argument("--max-frames", type=int, default=None, metavar="N",
                   help="video input: keep at most N sampled frames")
    r.add_argument("--seed", type=_seed, default=0, help="PRNG seed of the random weights (>= 0)")
    r.add_argument("--quiet", action="store_true", help="no progress bar (the summary is still printed)")
    r.add_argument("--config", help=argparse.SUPPRESS)      # tests: architecture JSON (reference format)
    r.set_defaults(func=cmd_reconstruct)

    e = sub.add_parser(
        "eval", help="score a reconstruction: Chamfer accuracy/completeness after Sim(3), RRA/RTA/AUC@30",
        description="Evaluate PRED (a reconstruct output folder or its predictions.npz) against GT.\n\n"
                    + _eval_epilog(),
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
    e.add_argument("--protocol", choices=("sim3", "fastvggt"), default="sim3",
                   help="sim3: Chamfer after a Sim(3) fit (default); fastvggt: the HTTM paper's table metric "
                        "(Acc / Comp / NC, mean and median; needs httm-jax[eval])")
    e.add_argument("--json", metavar="FILE", help="also write the metrics as JSON")
    e.add_argument("--force", action="store_true", help="replace an existing --json file written by eval")
    e.add_argument("--quiet", action="store_true", help="no progress output (warnings are still printed)")
    e.set_defaults(func=cmd_eval)

    ed = sub.add_parser(
        "eval-dataset", help="the paper's 7-Scenes / NRGBD table (FastVGGT's protocol): Acc, Comp, NC",
        description="Run the model on every test scene of ROOT and score it with FastVGGT's protocol (the "
                    "HTTM paper's table); resumable, several methods in one table. Needs httm-jax[eval].\n\n"
                    + _dataset_layouts(),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    ed.add_argument("dataset", choices=("7scenes", "nrgbd"))
    ed.add_argument("--root", required=True, metavar="DIR", help="the dataset folder (layout above)")
    ed.add_argument("--checkpoint", required=True, metavar="NAME_OR_PATH",
                    help="converted checkpoint (the paper: facebook/VGGT_tracker_fixed)")
    ed.add_argument("--kf", type=int, default=10, help="keyframe stride (default 10; the appendix: 3)")
    ed.add_argument("--method", nargs="+", choices=("dense", "fastvggt", "httm"), default=["httm"],
                    help="one or more methods, each a row of the table (default httm)")
    ed.add_argument("--q", type=float, default=0.2, help="HTTM kept query fraction (default 0.2)")
    ed.add_argument("--kv", type=float, default=0.3, help="HTTM kept key fraction (default 0.3)")
    ed.add_argument("--scenes", nargs="+", metavar="NAME",
                    help="only these scenes (7-Scenes: chess or chess/seq-03; NRGBD: folder names)")
    ed.add_argument("--out", required=True, metavar="DIR",
                    help="results folder (new, empty, or an earlier eval-dataset folder: resumed)")
    ed.add_argument("--dtype", choices=("auto", "float32", "bfloat16"), default="auto",
                    help="auto: bfloat16 on a GPU (as the protocol), float32 on CPU")
    ed.add_argument("--seed", type=int, default=0, help="seed of the protocol's point subsampling")
    ed.add_argument("--max-points", type=int, default=999_999, metavar="N",
                    help="cap of each cloud, drawn with --seed (the protocol's: 999999; lower only for a quick "
                         "look: the numbers are then not the protocol's; 0: no cap)")
    ed.add_argument("--force", action="store_true", help="recompute scenes already in --out")
    ed.add_argument("--quiet", action="store_true")
    ed.set_defaults(func=cmd_eval_dataset)

    v = sub.add_parser(
        "view", help="write a self-contained interactive 3D viewer (HTML + WebGL) of a reconstruction",
        description="Write RECON_DIR/viewer.html: points coloured by image or confidence, camera frustums with "
                    "their frames, a confidence slider and a frame filter. One file, no network needed.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    v.add_argument("recon", metavar="RECON_DIR", help="a folder written by `httm-vggt reconstruct`")
    v.add_argument("--out", default=None, metavar="FILE",
                   help="where to write the page (default RECON_DIR/viewer.html)")
    v.add_argument("--max-points", type=int, default=300_000, metavar="N", help="subsample to at most N points")
    v.add_argument("--open", action="store_true", help="open the page in the default browser")
    v.add_argument("--force", action="store_true", help="replace an existing --out file")
    v.add_argument("--quiet", action="store_true")
    v.set_defaults(func=cmd_view)

    b = sub.add_parser("bench", help="latency benchmark: dense / fastvggt / httm, random weights (httm_jax.run.bench)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    b.add_argument("--frames", default="2,4,8", help="comma-separated frame counts")
    b.add_argument("--merge", default="none,fastvggt,httm", help="merges to time, comma-separated")
    b.add_argument("--dtype", choices=DTYPES, default="float32")
    b.add_argument("--height", type=int, default=112, help="image height (multiple of 14)")
    b.add_argument("--width", type=int, default=154, help="image width (multiple of 14)")
    b.add_argument("--repeats", type=int, default=2)
    b.add_argument("--json", default=None, metavar="FILE", help="also write the result as JSON (default: none)")
    b.add_argument("--force", action="store_true", help="replace an existing --json file written by bench")
    b.add_argument("--quiet", action="store_true")
    b.add_argument("--config", default=None, help="architecture JSON (default: VGGT-1B), random weights")
    b.set_defaults(func=cmd_bench)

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
    st.add_argument("--repeats", type=int, default=2, help="timed attention calls per setting")
    st.add_argument("--error", choices=("depth", "points", "pose_enc"), default="points",
                    help="the error on the plot's y axis")
    st.add_argument("--no-point-head", action="store_true",
                    help="leave the point head out (faster; points = depth unprojected with the cameras)")
    st.add_argument("--no-plot", action="store_true", help="skip the PNG (no matplotlib needed)")
    st.add_argument("--seed", type=_seed, default=0, help="PRNG seed of the random weights (>= 0)")
    st.add_argument("--quiet", action="store_true")
    st.add_argument("--config", help=argparse.SUPPRESS)      # tests: architecture JSON (reference format)
    st.set_defaults(func=cmd_study)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return EXIT_USAGE
    from httm_jax.io import MissingExtraError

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


if __name__ == "__main__":
    console_main()
