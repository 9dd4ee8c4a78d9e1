"""Wall time and peak memory of `httm-vggt-convert` on a VGGT-1B-shaped random checkpoint.

    PYTHONPATH=. python3 benchmarks/convert.py                    # full VGGT-1B: a 5 GB file, ~10 GB of disk
    PYTHONPATH=. python3 benchmarks/convert.py --scale 0.25       # 6 of the 24 blocks per stack: quick

Writes a random safetensors file with the real key names and shapes (`tests/fixtures/vggt_1b_keys.json`;
--scale keeps that fraction of the aggregator's frame / global blocks and of the DINO blocks, with a matching
config), tensor by tensor, into a temporary folder; converts it in a subprocess (`python -m convert.cli`) and
reads that subprocess's peak RSS (getrusage RUSAGE_CHILDREN); optionally times `load_pretrained` the same way.
Target: peak RSS <= 1.3x the output's size. The baseline RSS of a subprocess that only imports the converter is
reported too (at small scales it dominates). Prints a table, writes JSON; the temporary folder is removed.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
_STACKED = re.compile(r"^(aggregator\.frame_blocks|aggregator\.global_blocks|aggregator\.patch_embed\.blocks)\.(\d+)\.")
TARGET_RATIO = 1.3


def scaled_config(scale: float):
    """VGGTConfig with round(24 * scale) blocks per stack (>= 1) and head layer indices scaled alike."""
    import dataclasses

    from httm_jax.models.vggt import VGGTConfig

    base = VGGTConfig()
    if scale >= 1:
        return base
    n = max(1, round(base.depth * scale))

    def idx(layers):
        return tuple(min(n - 1, i * n // base.depth) for i in layers)

    return dataclasses.replace(
        base, depth=n, dino=dataclasses.replace(base.dino, depth=n),
        dpt=dataclasses.replace(base.dpt, intermediate_layer_idx=idx(base.dpt.intermediate_layer_idx)),
        track_head=dataclasses.replace(base.track_head,
                                       intermediate_layer_idx=idx(base.track_head.intermediate_layer_idx)))


def model_keys(config, keys_1b: dict) -> dict:
    """The 1B keys restricted to config's block counts (and without track_head if the track head is off)."""
    out = {}
    for k, shape in keys_1b.items():
        m = _STACKED.match(k)
        if m and int(m.group(2)) >= config.depth:
            continue
        if k.startswith("track_head.") and not config.enable_track:
            continue
        out[k] = tuple(shape)
    return out


def write_random_checkpoint(path: pathlib.Path, keys: dict, seed: int = 0) -> int:
    """Random N(0, 0.02) float32 tensors, one at a time (never the whole file in memory)."""
    import numpy as np

    from httm_jax.weights.safetensors_io import write_safetensors_streaming

    rng = np.random.default_rng(seed)
    specs = [(k, np.float32, keys[k]) for k in sorted(keys)]
    arrays = ((rng.standard_normal(shape, dtype=np.float32) * np.float32(0.02)) for _, _, shape in specs)
    return write_safetensors_streaming(path, specs, arrays)


# Each child reports its own peak RSS (VmHWM of /proc/self/status): getrusage / wait4 ru_maxrss would also
# count the parent's RSS at the moment of the fork (Linux carries the pre-exec high-water mark over).
_REPORT = ("\nimport resource as _r\n"
           "try:\n    _k = [l for l in open('/proc/self/status') if l.startswith('VmHWM')][0].split()[1]\n"
           "except OSError:\n    _k = _r.getrusage(_r.RUSAGE_SELF).ru_maxrss\n"
           "print('PEAK_RSS_KIB', _k)\n")
CONVERT_CHILD = "import sys\nfrom convert.cli import main\nrc = main(sys.argv[1:])" + _REPORT + "sys.exit(rc)\n"
LOAD_CHILD = ("import sys, time, jax, httm_jax\nt = time.perf_counter()\n"
              "m, p = httm_jax.load_pretrained(sys.argv[1])\njax.block_until_ready(p)\n"
              "print('LOAD_S', time.perf_counter() - t)" + _REPORT)
BASE_CHILD = ("import convert.cli, httm_jax.weights.convert, httm_jax.weights.checkpoint, orbax.checkpoint, httm_jax.models.vggt"
              + _REPORT)


def _run_child(code: str, args: list[str], env: dict) -> tuple[float, int, str]:
    """Run `python -c code *args`; return (wall seconds, the child's own peak RSS in bytes, its output)."""
    cmd = [sys.executable, "-c", code, *args]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"child {args[:2]} failed ({proc.returncode}):\n{proc.stdout}")
    m = re.search(r"^PEAK_RSS_KIB (\d+)$", proc.stdout, re.M)
    return wall, int(m.group(1)) * 1024, proc.stdout


def _to_pt(src: pathlib.Path) -> pathlib.Path:
    """torch.save the safetensors file's tensors as model.pt (zip format, memory-mappable); removes src."""
    import torch
    from safetensors.torch import load_file

    pt = src.with_suffix(".pt")
    sd = load_file(str(src))
    torch.save(sd, pt)
    del sd
    src.unlink()
    return pt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scale", type=float, default=1.0, help="fraction of the 24 blocks per stack (default 1)")
    ap.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32", help="output dtype")
    ap.add_argument("--load", action="store_true", help="also time load_pretrained on the result")
    ap.add_argument("--pt", action="store_true",
                    help="convert a .pt (torch.save) copy instead; needs torch, and the parent holds the whole "
                         "state dict while saving it")
    ap.add_argument("--tmp", default=None, help="folder for the temporary files (default: the system temp)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "convert.json"))
    args = ap.parse_args(argv)
    if not 0 < args.scale <= 1:
        ap.error("--scale must be in (0, 1]")

    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    sys.path.insert(0, str(ROOT))
    from httm_jax.weights.convert import abstract_target
    from httm_jax.models.vggt import VGGTConfig

    config = scaled_config(args.scale)
    try:
        abstract_target(config)
    except NotImplementedError as e:  # the model does not build some head yet: benchmark without it
        import dataclasses

        print(f"note: {e}; benchmarking without the track head", file=sys.stderr)
        config = dataclasses.replace(config, enable_track=False)
    keys = model_keys(config, json.loads((ROOT / "tests" / "fixtures" / "vggt_1b_keys.json").read_text()))
    n_params = sum(int(__import__("math").prod(s)) for s in keys.values())
    itemsize = 4 if args.dtype == "float32" else 2
    out_bytes = n_params * itemsize
    need = n_params * 4 + out_bytes
    work_parent = pathlib.Path(args.tmp or tempfile.gettempdir())
    free = shutil.disk_usage(work_parent).free
    if free < 1.1 * need:
        print(f"error: {work_parent} has {free / 1e9:.1f} GB free, the benchmark needs {need / 1e9:.1f} GB "
              "(pass --tmp or a smaller --scale)", file=sys.stderr)
        return 1

    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    work = pathlib.Path(tempfile.mkdtemp(prefix="httm_convert_bench_", dir=work_parent))
    try:
        src, dst, cfg = work / "model.safetensors", work / "converted", work / "config.json"
        cfg.write_text(json.dumps(config.to_dict()))
        t0 = time.perf_counter()
        src_bytes = write_random_checkpoint(src, keys)
        if args.pt:
            src = _to_pt(src)
            src_bytes = src.stat().st_size
        gen_s = time.perf_counter() - t0

        base_s, base_rss, _ = _run_child(BASE_CHILD, [], env)
        conv_s, conv_rss, log = _run_child(
            CONVERT_CHILD, [str(src), str(dst), "--config", str(cfg), "--dtype", args.dtype, "-q"], env)
        disk = sum(f.stat().st_size for f in dst.rglob("*") if f.is_file())
        result = {
            "scale": args.scale, "source_format": "pt" if args.pt else "safetensors", "blocks_per_stack": config.depth, "track_head": config.enable_track,
            "tensors": len(keys), "parameters": n_params, "dtype": args.dtype,
            "source_bytes": src_bytes, "output_bytes": out_bytes, "output_disk_bytes": disk,
            "generate_s": gen_s, "convert_wall_s": conv_s, "convert_peak_rss_bytes": conv_rss,
            "baseline_rss_bytes": base_rss, "baseline_wall_s": base_s,
            "peak_rss_over_output": conv_rss / out_bytes,
            "peak_rss_minus_baseline_over_output": (conv_rss - base_rss) / out_bytes,
            "target_ratio": TARGET_RATIO, "converter_log": log.strip().splitlines()[-3:-1],
            "host": platform.node(), "cpus": os.cpu_count(), "python": platform.python_version(),
        }
        if args.load:
            load_s, load_rss, load_log = _run_child(LOAD_CHILD, [str(dst)], env)
            inner = float(re.search(r"^LOAD_S (\S+)$", load_log, re.M).group(1))
            result.update(load_process_wall_s=load_s, load_pretrained_s=inner, load_peak_rss_bytes=load_rss)
    finally:
        shutil.rmtree(work, ignore_errors=True)

    gb = lambda b: f"{b / 1e9:.3f} GB"  # noqa: E731
    rows = [
        ("blocks per stack", f"{config.depth} (scale {args.scale:g}){'' if config.enable_track else ', no track head'}"),
        ("tensors / parameters", f"{len(keys):,} / {n_params:,}"),
        (f"source ({'.pt' if args.pt else 'safetensors'}, fp32)", gb(src_bytes)),
        (f"output params ({args.dtype})", f"{gb(out_bytes)} in memory, {gb(disk)} on disk"),
        ("convert wall time", f"{conv_s:.1f} s (generation took {gen_s:.1f} s)"),
        ("convert peak RSS", f"{gb(conv_rss)} = {conv_rss / out_bytes:.2f}x output (target <= {TARGET_RATIO}x)"),
        ("baseline RSS (imports only)", f"{gb(base_rss)}; peak - baseline = {(conv_rss - base_rss) / out_bytes:.2f}x"
                                        " output"),
    ]
    if args.load:
        rows.append(("load_pretrained", f"{result['load_pretrained_s']:.1f} s (process {load_s:.1f} s), peak RSS "
                                        f"{gb(result['load_peak_rss_bytes'])}"))
    w = max(len(r[0]) for r in rows)
    print("httm-vggt-convert benchmark (provisional: shared machine)")
    for k, v in rows:
        print(f"  {k:<{w}}  {v}")
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(__import__("httm_jax.safety").safety.dumps_strict(result, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
