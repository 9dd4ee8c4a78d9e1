"""The main job cold and warm: `httm-vggt reconstruct --out r` (VGGT-1B, random weights, the bundled sample
frames) run in fresh processes, first with an empty compile cache (cold), then again on the cache it filled
(warm); each pair in a fresh cache folder. Reports the CLI's compile stage (its `timings_s["compile"]`: the
memory-plan check, the cache set-up and compile_forward) and its wall time; the target is warm < 10% of cold.

    python3 benchmarks/compile_cache.py                 # 2 cold / warm pairs (about 4 x 2-9 min on the 2-core VM)
    python3 benchmarks/compile_cache.py --pairs 1 --out /tmp/cc.json
    python3 benchmarks/compile_cache.py --split         # where the compile stage's seconds go, cold and warm

--split times the phases of the main job's compile_forward (compile_cache.compile_cached) in a cold and a
warm process: the cache key, reading the stored program, exporting (tracing + lowering the model) on a miss,
lowering `exported.call`, and XLA's compile or its persistent cache's answer (JAX's own retrieval time too).

The pairs run one after another on the same machine; on a shared machine compare the ratios of each pair.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from a checkout without installing
    sys.path.insert(0, str(ROOT))

from benchmarks._common import machine, print_table, write_result  # noqa: E402


def _find_timings(out: pathlib.Path) -> dict:
    """The CLI's run record (cameras.json's "run": the dict that holds `timings_s`)."""
    def search(obj):
        if isinstance(obj, dict):
            if "timings_s" in obj:
                return obj
            for v in obj.values():
                found = search(v)
                if found is not None:
                    return found
        return None

    for p in sorted(out.rglob("*.json")):
        try:
            found = search(json.loads(p.read_text()))
        except (OSError, ValueError):
            continue
        if found is not None:
            return found
    raise RuntimeError(f"no timings_s in the JSON files under {out}")


def run_job(work: pathlib.Path, label: str, extra: list[str]) -> dict:
    """One `httm-vggt reconstruct` in a fresh process with its caches in `work`."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"),
               HTTM_JAX_CACHE=str(work / "httm_jax"), HTTM_JAX_COMPILE_CACHE=str(work / "compile-cache"))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)             # the CLI's own cache folder, fresh for each pair
    out = work / f"r_{label}"
    load0 = os.getloadavg()[0]
    t = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "httm_jax.cli", "reconstruct", "--out", str(out), "--quiet",
                          *extra], env=env, capture_output=True, text=True, cwd=work)
    wall = time.perf_counter() - t
    if res.returncode:
        raise RuntimeError(f"{label}: httm-vggt reconstruct failed ({res.returncode}):\n{res.stderr[-3000:]}")
    meta = _find_timings(out)
    files = sorted(p.name for p in (work / "compile-cache").rglob("*") if p.is_file())
    return {"run": label, "compile_s": float(meta["timings_s"]["compile"]), "wall_s": wall,
            "timings_s": meta["timings_s"], "load_avg_1min_before": load0, "load_avg_1min_after": os.getloadavg()[0],
            "cache_files": len(files), "programs": sum(f.endswith(".jaxprog") for f in files)}


_SPLIT_CHILD = """
import dataclasses, json, sys, time
import jax
from httm_jax.models.vggt import VGGT, VGGTConfig, abstract_params
from httm_jax.ops.config import merge_config
from httm_jax.run import compile_cache as cc, load_frames, one_step_program, sample_frames_dir

events = {}
jax.monitoring.register_event_duration_secs_listener(
    lambda name, secs, **kw: events.__setitem__(name, events.get(name, 0.0) + secs))
cc.enable_compile_cache(True)
cfg = dataclasses.replace(VGGTConfig(enable_track=False, dtype="float32"), merge=merge_config("httm"))
batch = load_frames(sample_frames_dir(), mode="crop").images[None]
params = abstract_params(cfg)                     # the shapes of random_params (the CLI's weights)
fn, donate = one_step_program(VGGT(cfg))
phases, t = {}, time.perf_counter()

def phase(name):
    global t
    now = time.perf_counter()
    phases[name] = phases.get(name, 0.0) + now - t
    t = now

digest = cc.program_key((cfg, False), (params, batch), donate)
phase("cache key")
path = cc.programs_folder() / f"forward-{digest}.jaxprog"
exported = cc._read_entry(path, digest)
phase("read program")
if exported is None:
    exported = cc._export(fn, (params, batch))
    phase("export: trace + lower the model")
    cc._write_entry(path, digest, exported)
    phase("write program")
lowered = jax.jit(exported.call, donate_argnums=donate).trace(params, batch).lower()
phase("lower exported.call")
lowered.compile()
phase("compile: XLA or its cache")
print(json.dumps({"phases_s": phases, "total_s": sum(phases.values()),
                  "jax_events_s": {k: v for k, v in events.items() if "compil" in k or "cache" in k}}))
"""


def split(work: pathlib.Path) -> list[dict]:
    """The phases of the main job's compile in a cold, then a warm process sharing `work`'s caches."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"),
               HTTM_JAX_CACHE=str(work / "httm_jax"), HTTM_JAX_COMPILE_CACHE=str(work / "compile-cache"))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    rows = []
    for label in ("cold", "warm"):
        res = subprocess.run([sys.executable, "-c", _SPLIT_CHILD], env=env, capture_output=True, text=True, cwd=work)
        if res.returncode:
            raise RuntimeError(f"split {label} failed:\n{res.stderr[-3000:]}")
        rows.append({"run": label, **json.loads(res.stdout.strip().splitlines()[-1])})
    return rows


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=2, help="cold / warm pairs, each in a fresh cache folder")
    ap.add_argument("--out", default=None, help="JSON (default benchmarks/results/compile_cache_main_job.json)")
    ap.add_argument("--keep", action="store_true", help="keep the temporary folders (printed)")
    ap.add_argument("--split", action="store_true", help="time the compile's phases instead (see above)")
    ap.add_argument("args", nargs="*", help="more `httm-vggt reconstruct` options (after --)")
    a = ap.parse_args(argv)
    if a.split:
        work = pathlib.Path(tempfile.mkdtemp(prefix="compile_cache_split_"))
        try:
            runs = split(work)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        names = list(dict.fromkeys(k for r in runs for k in r["phases_s"]))
        print_table([{"phase": n, **{r["run"]: r["phases_s"].get(n, 0.0) for r in runs}} for n in names]
                    + [{"phase": "total", **{r["run"]: r["total_s"] for r in runs}}], ["phase", "cold", "warm"],
                    "compile_forward of the main job (VGGT-1B, 4 sample frames), seconds")
        result = {"benchmark": "compile_cache_split", "machine": {**machine(), "cpu_count": os.cpu_count()},
                  "load_avg_1min": os.getloadavg()[0], "runs": runs}
        write_result(result, a.out, "compile_cache_split.json")
        return result
    rows = []
    for pair in range(1, a.pairs + 1):
        work = pathlib.Path(tempfile.mkdtemp(prefix=f"compile_cache_pair{pair}_"))
        try:
            cold = run_job(work, "cold", a.args)
            warm = run_job(work, "warm", a.args)
        finally:
            if a.keep:
                print(f"kept {work}")
            else:
                shutil.rmtree(work, ignore_errors=True)
        for r in (cold, warm):
            r["pair"] = pair
            r["warm_over_cold"] = warm["compile_s"] / cold["compile_s"]
            rows.append(r)
    print_table(rows, ["pair", "run", "compile_s", "warm_over_cold", "wall_s", "load_avg_1min_before",
                       "programs", "cache_files"],
                "httm-vggt reconstruct --out r (VGGT-1B random weights, sample frames): cold / warm compile cache")
    result = {"benchmark": "compile_cache_main_job", "command": "httm-vggt reconstruct --out r " + " ".join(a.args),
              "machine": {**machine(), "cpu_count": os.cpu_count()}, "target": "warm compile_s < 0.10 x cold",
              "rows": rows}
    write_result(result, a.out, "compile_cache_main_job.json")
    return result


if __name__ == "__main__":
    main()
