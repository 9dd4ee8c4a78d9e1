"""`httm-vggt reconstruct`: frames (a folder, image files, a video; none: the bundled samples) -> depth,
cameras and points on disk, optionally a COLMAP / nerfstudio export refined by bundle adjustment (--ba)."""

from __future__ import annotations

import argparse
import dataclasses
import pathlib

from httm_jax.cli.common import (DTYPES, EXIT_OK, CLIError, Stages, StepProgress, add_devices, add_seed,
                                 checkpoint_is_local, consoles, detail_progress, load_model, refuse_unused_options,
                                 resolve_checkpoint)

# the merge registry's names (httm_jax.ops.config.MERGE_NAMES), and "none": the spelling of dense the README
# documents for this command
MERGE_CHOICES = ("httm", "fastvggt", "dense", "none")
# the --ba settings and their defaults (run.BundleAdjustConfig's): set without --ba they are refused
BA_OPTIONS = {"--ba-query-frames": 3, "--ba-query-points": 1024, "--ba-query-method": "grid",
              "--ba-vis-thresh": 0.2, "--ba-conf-thresh": 0.2, "--ba-max-error": 8.0, "--ba-refine-focal": False}
# the options shaping the --colmap / --nerfstudio cameras, and their defaults
EXPORT_CAMERA_OPTIONS = {"--camera-model": "PINHOLE", "--shared-camera": False}


def add_parser(sub) -> None:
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
    r.add_argument("--merge", choices=MERGE_CHOICES, default="httm",
                   help="token merging in global attention: HTTM, FastVGGT, or dense (none: the same)")
    r.add_argument("--dtype", choices=DTYPES, default="float32",
                   help="bfloat16: the official mixed-precision recipe")
    r.add_argument("--mode", choices=("crop", "pad"), default="crop",
                   help="crop: width 518, centre-crop height > 518; pad: longer side 518, pad to 518x518")
    r.add_argument("--conf-threshold", type=float, default=50.0, metavar="P",
                   help="leave the P%% least confident pixels out of points.ply (and the --colmap/--glb points)")
    r.add_argument("--frames-chunk", type=int, default=None, metavar="N",
                   help="frames per DPT-head chunk (lower: less memory; default: the model's, 8)")
    r.add_argument("--offload-kept-layers", action="store_true",
                   help="keep the aggregator layers the heads read in host memory (the aggregator then runs one "
                        "program per segment): more frames on one GPU (VGGT-1B httm on an H100: about 3250 "
                        "instead of 2050, docs/MEMORY.md), a host copy of each layer")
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
    r.add_argument("--camera-model", choices=("PINHOLE", "SIMPLE_PINHOLE"),
                   default=EXPORT_CAMERA_OPTIONS["--camera-model"],
                   help="camera model of --colmap / --nerfstudio (SIMPLE_PINHOLE: one focal length)")
    r.add_argument("--shared-camera", action="store_true",
                   help="--colmap / --nerfstudio: one camera for all frames (the mean; frames of one size)")
    r.add_argument("--ba", action="store_true",
                   help="bundle-adjust the --colmap / --nerfstudio cameras with the model's own tracks "
                        "(needs the checkpoint's track head and httm-jax[colmap])")
    r.add_argument("--ba-query-frames", type=int, default=BA_OPTIONS["--ba-query-frames"], metavar="N",
                   help="--ba: frames whose pixels are tracked (one aggregator + track-head pass each)")
    r.add_argument("--ba-query-points", type=int, default=BA_OPTIONS["--ba-query-points"], metavar="N",
                   help="--ba: pixels per query frame")
    r.add_argument("--ba-query-method", choices=("grid", "keypoints"), default=BA_OPTIONS["--ba-query-method"],
                   help="--ba: query pixels on a grid or at image corners")
    r.add_argument("--ba-vis-thresh", type=float, default=BA_OPTIONS["--ba-vis-thresh"], metavar="V",
                   help="--ba: the track head's visibility an observation needs")
    r.add_argument("--ba-conf-thresh", type=float, default=BA_OPTIONS["--ba-conf-thresh"], metavar="C",
                   help="--ba: the track head's confidence an observation needs")
    r.add_argument("--ba-max-error", type=float, default=BA_OPTIONS["--ba-max-error"], metavar="PX",
                   help="--ba: drop observations reprojecting farther than PX original pixels")
    r.add_argument("--ba-refine-focal", action="store_true",
                   help="--ba: refine the focal lengths too (weakly constrained on short baselines)")
    r.add_argument("--fps", type=float, default=None,
                   help="video input: frames sampled per second (default 2; needs httm-jax[video])")
    r.add_argument("--max-frames", type=int, default=None, metavar="N",
                   help="video input: keep at most N sampled frames")
    add_devices(r)
    add_seed(r)
    r.add_argument("--quiet", action="store_true", help="no progress bar (the summary is still printed)")
    r.add_argument("--config", help=argparse.SUPPRESS)      # tests: architecture JSON (reference format)
    r.set_defaults(func=run)


def run(args) -> int:
    out_console, err_console = consoles(args.quiet)
    from httm_jax.run import (bundle_adjust, collect_inputs, describe_bundle_adjustment, load_frames, reconstruct,
                              sample_frames_dir)
    from httm_jax.ops.config import merge_config
    from httm_jax.io.export import check_output_dir
    from httm_jax.parallel.device_memory import plan_devices

    merge = "dense" if args.merge == "none" else args.merge
    if not 0.0 <= args.conf_threshold < 100.0:
        raise CLIError(f"--conf-threshold {args.conf_threshold} must be a percentile in [0, 100)")
    if args.frames_chunk is not None and args.frames_chunk < 1:
        raise CLIError(f"--frames-chunk {args.frames_chunk} must be >= 1")
    if args.max_points < 1:
        raise CLIError(f"--max-points {args.max_points} must be >= 1")
    if args.glb:
        from httm_jax.io import require

        require("trimesh", "glb", "--glb")                 # a missing extra fails before any work
    ba_config = _ba_config(args)
    # bad inputs fail before the progress bar; the frames are then read from what was collected here
    source = collect_inputs(args.images, fps=args.fps, max_frames=args.max_frames)
    if source.video is not None:
        from httm_jax.io import require

        require("av", "video", "video input")
    else:
        _check_frames(args, ba_config, source.paths)
    local_ckpt = args.checkpoint and checkpoint_is_local(args.checkpoint)
    inputs = [*args.images, *source.paths, *([args.checkpoint] if local_ckpt else [])]
    check_output_dir(args.out, force=args.force, inputs=inputs)     # before any work: see httm_jax.safety
    # download / convert before the stage bar starts
    resolved = resolve_checkpoint(args.checkpoint, quiet=args.quiet) if args.checkpoint else None

    comparing = args.compare and merge != "dense"
    stages = ["preprocess", "load model", "compile", "inference"]
    if comparing:
        stages += ["compile (dense)", "inference (dense)"]
    stages += ["bundle adjustment"] * (ba_config is not None) + ["export"]
    with Stages(stages, err_console) as st:
        frames = st.run("preprocess", load_frames, source, mode=args.mode,
                        warn=lambda m: st.warn(f"[yellow]warning:[/] {m}"))
        n = len(frames.names)
        if frames.bundled:
            st.log(f"No images given: using the {n} bundled sample frames in {sample_frames_dir()} "
                   "(kitchen scene, Mip-NeRF 360).")
        if frames.source:
            st.log(f"{frames.source}: {n} frame(s) sampled at {args.fps or 2.0:g} fps "
                   f"(t = {frames.times_s[0]:.2f} .. {frames.times_s[-1]:.2f} s)")
        config, params, random_weights = st.run(
            "load model", load_model, checkpoint=args.checkpoint, config_json=args.config, dtype=args.dtype,
            seed=args.seed, log=st.log, frames_chunk=args.frames_chunk, track_head=args.ba, quiet=args.quiet,
            resolved=resolved)
        if args.offload_kept_layers:
            config = dataclasses.replace(config, offload_kept_layers=True)
        merged_cfg = dataclasses.replace(config, merge=merge_config(merge))
        if merge == "httm" and n < merged_cfg.merge.temporal_block:
            st.log(f"note: {n} frame(s) < HTTM temporal block {merged_cfg.merge.temporal_block}: "
                   "the block is clipped to the sequence.")
        devices = plan_devices(merged_cfg, params, n, *frames.images.shape[1:3], args.devices)
        if devices > 1:
            merged_cfg = _merge_within_shards(merged_cfg, n, devices, st.log)
            st.log(f"{n} frames split over {devices} devices ({n // devices} a device)")
        runs: dict[str, list[float]] = {"merged": [], "dense": []}

        def _reconstruct(cfg, key, n_runs):
            """reconstruct with the bar: a sequence longer than one DPT chunk runs in steps, so that the
            bar says where inference is and the first chunk gives an ETA (run.runs_in_steps)."""
            suffix = "" if key == "merged" else " (dense)"
            progress = StepProgress(st, "compile" + suffix, "inference" + suffix, runs[key])
            rec = reconstruct(frames, cfg, params, mode=args.mode, runs=n_runs, on_step=progress,
                                on_compiled=progress.compiled, devices=devices)
            progress.finish()
            return rec

        # With --compare each variant runs twice and the faster run counts (the first run of an executable
        # can carry one-time costs); the first merged run's outputs are the ones written.
        recon = _reconstruct(merged_cfg, "merged", 1 + comparing)
        if comparing:
            _reconstruct(dataclasses.replace(config, merge=None), "dense", 2)
        meta = {
            "merge": merge, "merge_config": merged_cfg.to_dict()["merge"], "dtype": args.dtype,
            "mode": args.mode, "checkpoint": args.checkpoint, "random_weights": random_weights,
            "offload_kept_layers": bool(merged_cfg.offload_kept_layers),
            "num_frames": n, "devices": devices, "image_size_hw": list(frames.images.shape[1:3]),
            "conf_threshold_percentile": args.conf_threshold,
            "timings_s": dict(st.times), "inference_runs_s": runs,
        }
        if frames.source:
            meta["video"] = {"path": frames.source, "fps": args.fps or 2.0, "max_frames": args.max_frames}
        sparse = None
        if ba_config is not None:
            sparse, meta["bundle_adjustment"] = st.run("bundle adjustment", bundle_adjust, recon,
                                                       merged_cfg, params, ba_config,
                                                       on_step=detail_progress(st, "bundle adjustment"))
            st.log(describe_bundle_adjustment(meta["bundle_adjustment"]))
        info = st.run("export", recon.save, args.out, conf_threshold=args.conf_threshold,
                      max_points=args.max_points, force=args.force, preview=not args.no_preview,
                      colmap=args.colmap, glb=args.glb, nerfstudio=args.nerfstudio, camera_model=args.camera_model,
                      shared_camera=args.shared_camera, sparse=sparse, meta=meta, inputs=inputs,
                      on_step=detail_progress(st, "export"))
        for note in info.get("warnings", []):
            st.warn(f"[bold red]WARNING:[/] {note}")
        info["bundle_adjustment"] = meta.get("bundle_adjustment")

    _print_summary(out_console, args, merge, st.times, runs, info, n, frames.images.shape[1:3], random_weights)
    return EXIT_OK


def _merge_within_shards(config, frames: int, devices: int, log):
    """config with an HTTM temporal_block that keeps every temporal group inside one device's frames
    (ops.sharded.aligned_temporal_block: the nearest block below that divides the frames a device holds, or
    those frames when the block is larger); the change is logged and recorded in the run's config, since it is
    another method than one device's. Any other merge, or a block that divides a device's frames, is returned
    as it is."""
    import dataclasses

    from httm_jax.ops.config import HTTMConfig
    from httm_jax.ops.sharded import aligned_temporal_block

    merge = config.merge
    if not isinstance(merge, HTTMConfig):
        return config
    block = aligned_temporal_block(merge.temporal_block, frames, devices)
    if block == merge.temporal_block:                              # already inside the shards
        return config
    log(f"note: HTTM temporal block {merge.temporal_block} -> {block}, so that every temporal group lies within "
        f"the {frames // devices} frames of one device (one device would group {min(merge.temporal_block, frames)}"
        f" frames; --devices 1 keeps that)")
    return dataclasses.replace(config, merge=dataclasses.replace(merge, temporal_block=block))


def _ba_config(args):
    """--ba and its settings -> run.BundleAdjustConfig (None without --ba); checked before any work."""
    refuse_unused_options(args, EXPORT_CAMERA_OPTIONS, "--colmap / --nerfstudio", args.colmap or args.nerfstudio)
    refuse_unused_options(args, BA_OPTIONS, "--ba", args.ba)
    if not args.ba:
        return None
    if not (args.colmap or args.nerfstudio):
        raise CLIError("--ba refines the cameras of the COLMAP / nerfstudio export: add --colmap and/or "
                       "--nerfstudio")
    from httm_jax.io import require

    require("pycolmap", "colmap", "--ba")
    from httm_jax.run import BundleAdjustConfig

    try:
        return BundleAdjustConfig(
            query_frames=args.ba_query_frames, query_points=args.ba_query_points,
            query_method=args.ba_query_method, vis_thresh=args.ba_vis_thresh, conf_thresh=args.ba_conf_thresh,
            max_reproj_error=args.ba_max_error, refine_focal_length=args.ba_refine_focal,
            camera_model=args.camera_model, shared_camera=args.shared_camera)
    except ValueError as e:
        raise CLIError(f"--ba: {e}") from None


def _check_frames(args, ba_config, paths) -> None:
    """What the image files decide, before the model loads: --ba's query frames against the frame count and
    --shared-camera's one image size (read from the files' headers)."""
    n = len(paths)
    if ba_config is not None:
        if n < 2:
            raise CLIError(f"--ba needs at least two frames; {n} given")
        if ba_config.query_frames > n:
            raise CLIError(f"--ba-query-frames {ba_config.query_frames} is more than the {n} frames given: "
                           f"pass at most {n}")
    if args.shared_camera:
        from PIL import Image

        from httm_jax.io.colmap import check_one_size

        sizes = []
        for p in paths:
            with Image.open(p) as im:
                sizes.append(im.size)
        try:
            check_one_size(sizes, [pathlib.Path(p).name for p in paths])
        except ValueError as e:
            raise CLIError(str(e)) from None


def _video_extensions():
    from httm_jax.io.video import VIDEO_EXTENSIONS

    return VIDEO_EXTENSIONS


def _print_summary(console, args, merge, times, runs, info, n_frames, hw, random_weights) -> None:
    from rich.table import Table

    table = Table(title="httm-vggt reconstruct",
                  caption=f"{n_frames} frame(s) at {hw[0]}x{hw[1]}, merge={merge}, dtype={args.dtype}")
    table.add_column("stage")
    table.add_column("time (s)", justify="right")
    for name, t in times.items():
        table.add_row(name, f"{t:.2f}")
    table.add_row("total", f"{sum(times.values()):.2f}", style="bold")
    console.print(table)
    if runs["dense"]:
        t_dense, t_merged = min(runs["dense"]), min(runs["merged"])
        console.print(f"speed-up of {merge} over dense attention: [bold]{t_dense / max(t_merged, 1e-9):.2f}x[/] "
                      f"({t_dense:.2f} s -> {t_merged:.2f} s per forward pass, best of 2, compile excluded)")
    elif args.compare:
        console.print(f"--compare: --merge {args.merge} is the dense baseline itself; nothing to compare.")
    console.print(f"wrote {', '.join(info['files'])} ({info['num_points']:,} points) to {args.out}")
    if info.get("bundle_adjustment"):
        from httm_jax.run import describe_bundle_adjustment

        console.print(describe_bundle_adjustment(info["bundle_adjustment"]))
    if random_weights:
        console.print("[yellow]random weights: the geometry above is meaningless (pass --checkpoint).[/]")
