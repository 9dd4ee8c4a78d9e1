"""Frames in, the forward pass, the reconstruction out: the path every command runs the model through.

    from httm_jax import load_pretrained
    from httm_jax.run import reconstruct, bundle_adjust

    model, params = load_pretrained("facebook/VGGT-1B")
    rec = reconstruct(["frames/"], model, params)          # or a video, or an [S, H, W, 3] array
    rec.save("out/", colmap=True, glb=True)
    sparse, stats = bundle_adjust(rec, model, params)      # needs a checkpoint with the track head
    rec.save("out_ba/", colmap=True, nerfstudio=True, sparse=sparse)

Modules: frames.py (`load_frames`, `frames_from_array`, `Frames`), forward.py (`compile_forward`, `run_forward`,
`StagedForward`, `ShardedForward`: the one compile-and-run path, whole, in steps, or the frames split over
devices), offload.py (`offload_programs`, `OffloadedSteps`: StagedForward with the kept layers on the host, the
aggregator one segment per program), reconstruction.py (`decode`, `Reconstruction`, `reconstruct`), tracks.py (`predict_tracks`,
`bundle_adjust`), bench.py (the latency benchmark of `httm-vggt bench`), compile_cache.py (the compile
and program caches), steps.py (the progress of a run in steps).
"""

from httm_jax.run.forward import (ShardedForward, StagedForward, check_batch, compile_forward, compile_tracks,
                                  one_step_program, run_forward, runs_in_steps)
from httm_jax.run.frames import (Frames, Inputs, collect_image_paths, collect_inputs, frames_from_array, load_frames,
                                 sample_frames_dir)
from httm_jax.run.reconstruction import Reconstruction, decode, reconstruct
from httm_jax.run.tracks import (BundleAdjustConfig, bundle_adjust, describe_bundle_adjustment, predict_tracks,
                                 require_track_head)

__all__ = ["BundleAdjustConfig", "Frames", "Inputs", "Reconstruction", "ShardedForward", "StagedForward",
           "bundle_adjust", "check_batch", "collect_image_paths", "collect_inputs", "compile_forward", "compile_tracks", "decode",
           "describe_bundle_adjustment", "frames_from_array",
           "load_frames", "one_step_program", "predict_tracks", "reconstruct", "require_track_head",
           "run_forward", "runs_in_steps", "sample_frames_dir"]
