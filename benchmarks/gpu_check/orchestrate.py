"""The command line and the orchestrator: it opens the JSON and the log, starts one subprocess per phase of
the plan while the budget allows, copies their output into the log, kills a phase at the deadline and writes
the summary. `--phase` (internal) makes the process one of those phases instead."""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import threading
import time

from benchmarks.gpu_check.plan import (ESTIMATE_S, LOG_NAME, PAPER_A100_S, PHASE_START_S, PLAN, ROOT, SCHEMA,
                                       SMOKE_PLAN, SMOKE_SKIP, plan_items)
from benchmarks.gpu_check.report import _LOG, Report, log, summarize
from benchmarks.gpu_check.weights import work_dir


def parse_args(argv=None):
    from benchmarks import gpu_check

    p = argparse.ArgumentParser(prog="benchmarks/gpu_check.sh", description=gpu_check.__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out_dir", help="folder for gpu_check.json and gpu_check.log (created)")
    p.add_argument("--budget-s", type=float, default=480.0, help="wall-clock budget of the whole run")
    p.add_argument("--smoke", action="store_true", help="CPU, tiny config and shapes (the test suite's run)")
    p.add_argument("--refs", default=os.environ.get("HTTM_REFS"),
                   help="folder with vggt/, FastVGGT/ (and stubs/) reference sources (default $HTTM_REFS)")
    p.add_argument("--work-dir", default=None,
                   help="folder for the shared safetensors weights (default $TMPDIR/httm_gpu_check)")
    p.add_argument("--only", default=None, help="comma-separated items to run (default: the whole plan)")
    p.add_argument("--phase", default=None, help=argparse.SUPPRESS)      # internal: run one phase
    p.add_argument("--items", default="", help=argparse.SUPPRESS)
    p.add_argument("--deadline", type=float, default=None, help=argparse.SUPPRESS)
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.phase is None:
        return orchestrate(args)
    items = [it for it in args.items.split(",") if it]
    if args.phase == "jax":
        from benchmarks.gpu_check.jax_phase import JaxPhase

        return JaxPhase(args).run(items)
    if args.phase in ("torch-vggt", "torch-fastvggt"):
        from benchmarks.gpu_check.torch_phase import TorchPhase

        return TorchPhase(args, args.phase.split("-")[1]).run(items)
    raise SystemExit(f"unknown phase {args.phase!r}")


def open_report(out: pathlib.Path, args, only: set | None, t0: float) -> Report:
    """The run's JSON: a new one, or with --only an earlier run's, whose rows of those items the rerun replaces."""
    rep = Report(out)
    if rep.data and only is None:
        raise SystemExit(f"{rep.path} exists: give a new OUT_DIR, or --only ITEMS to add items to this run")
    if rep.data:
        rep.data.setdefault("reruns", []).append({"started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ"),
                                                  "only": sorted(only), "budget_s": args.budget_s})
        rep.data["skipped"] = [s_ for s_ in rep.data.get("skipped", []) if s_["item"] not in only]
        rep.data["done"] = [d_ for d_ in rep.data.get("done", []) if d_ not in only]
    else:
        rep.data = {"schema": SCHEMA, "smoke": args.smoke, "budget_s": args.budget_s,
                    "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t0)),
                    "plan": plan_items(), "refs": args.refs,
                    "paper_a100_s": PAPER_A100_S, "skipped": [], "errors": {}, "phases": []}
    rep.save()
    if args.smoke:  # the GPU plan's items the smoke plan leaves out, each with its reason
        ran = set(plan_items(SMOKE_PLAN))
        for it in rep.data["plan"]:
            if it not in ran and (only is None or it in only):
                reason = SMOKE_SKIP.get(it, "smoke: runs the same code as a smoke item at another size")
                rep.data["skipped"].append({"item": it, "reason": reason})
        rep.save()
    return rep


def phase_command(args, out: pathlib.Path, runtime: str, items: list[str], deadline: float) -> list[str]:
    """The subprocess of one phase: this package with --phase, the run's options passed on."""
    cmd = [sys.executable, "-m", "benchmarks.gpu_check", str(out), "--phase", runtime,
           "--items", ",".join(items), "--deadline", str(deadline), "--work-dir", str(work_dir(args))]
    if args.smoke:
        cmd.append("--smoke")
    if args.refs:
        cmd += ["--refs", args.refs]
    return cmd


def run_phase(cmd: list[str], logf, timeout_s: float) -> tuple[int, bool]:
    """Runs one phase, its output copied to stdout and the log as it comes. -> (exit status, killed at timeout)."""
    path = os.pathsep.join([str(ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p])
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=path))

    def pump():
        for line in proc.stdout:
            sys.stdout.write(line)
            logf.write(line)
            logf.flush()

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    killed = False
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        killed = True
    reader.join(timeout=5)
    return proc.returncode, killed


def orchestrate(args) -> int:
    out = pathlib.Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    deadline = t0 + args.budget_s
    only = set(args.only.split(",")) if args.only else None
    rep = open_report(out, args, only, t0)
    logf = open(out / LOG_NAME, "a")
    _LOG.append(logf)
    failed = False
    for runtime, items in SMOKE_PLAN if args.smoke else PLAN:
        items = [it for it in items if only is None or it in only]
        if not items:
            continue
        left = deadline - time.time()
        if left < PHASE_START_S[runtime] + min(ESTIMATE_S.get(it, 0) for it in items) and not args.smoke:
            for it in items:
                rep.skip(it, f"budget: {left:.0f} s left before the phase started")
            continue
        log(f"phase {runtime}: {', '.join(items)}  ({left:.0f} s of budget left)")
        t = time.time()
        returncode, killed = run_phase(phase_command(args, out, runtime, items, deadline), logf,
                                       max(1.0, deadline - time.time() + (60 if args.smoke else 5)))
        with rep.edit() as data:
            data["phases"].append({"runtime": runtime, "items": items, "wall_s": round(time.time() - t, 1),
                                   "returncode": returncode, "killed_at_budget": killed})
            if killed:
                done = set(data.get("done", []))
                for it in items:
                    if it not in done:
                        data["skipped"].append({"item": it, "reason": "budget: phase killed at the deadline"})
            elif returncode != 0:
                failed = True
                data["errors"].setdefault(f"phase {runtime}", f"exit status {returncode} (see the log)")
    with rep.edit() as data:
        data["elapsed_s"] = round(time.time() - t0, 1)
        data["summary"] = summarize(data)
        budget_cut = [s_["item"] for s_ in data["skipped"] if s_["reason"].startswith("budget")]
        if budget_cut:
            need = sum(ESTIMATE_S.get(it, 10) for it in budget_cut) + sum(PHASE_START_S.values())
            data["rerun_skipped"] = (f"bash benchmarks/gpu_check.sh {out} --only {','.join(budget_cut)}"
                                     + (f" --budget-s {need:.0f}" if need > args.budget_s else ""))
            log(f"skipped for the budget; to measure them: {data['rerun_skipped']}")
    log(f"wrote {rep.path} ({rep.data['elapsed_s']:.0f} s); summary: {json.dumps(rep.data['summary'])}")
    _LOG.remove(logf)
    logf.close()
    return 1 if (failed or rep.data.get("errors")) else 0
