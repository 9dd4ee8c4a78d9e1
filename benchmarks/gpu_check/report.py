"""OUT_DIR/gpu_check.json as every process of the run shares it, the log line, and the summary of the
headline ratios."""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import time

from benchmarks.gpu_check.plan import JSON_NAME


class Report:
    """OUT_DIR/gpu_check.json, rewritten (atomically) after every change. Phases run one after another and each
    re-reads the file before a change, so a row written by an earlier process is never lost."""

    def __init__(self, out: pathlib.Path):
        self.path = out / JSON_NAME
        self.data = json.loads(self.path.read_text()) if self.path.exists() else {}

    def save(self):
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.data, indent=1, default=_jsonable))
        os.replace(tmp, self.path)

    def reload(self):
        self.data = json.loads(self.path.read_text()) if self.path.exists() else {}

    @contextlib.contextmanager
    def edit(self):
        """`with rep.edit() as data:` the file's current contents to change in place, saved at the end."""
        self.reload()
        yield self.data
        self.save()

    def put(self, section: str, key: str, value):
        with self.edit() as data:
            data.setdefault(section, {})[key] = value

    def skip(self, item: str, reason: str):
        with self.edit() as data:
            data.setdefault("skipped", []).append({"item": item, "reason": reason})


def _jsonable(x):
    try:
        import numpy as np

        if isinstance(x, np.generic):
            return x.item()
        if isinstance(x, np.ndarray):
            return x.tolist()
    except ImportError:
        pass
    return str(x)


_LOG = []  # the orchestrator's open log file (phases print to the pipe it copies into the log)


def log(msg: str):
    line = f"[{time.strftime('%H:%M:%S')}] {msg}"
    print(line, flush=True)
    for f in _LOG:
        f.write(line + "\n")
        f.flush()


def summarize(d: dict) -> dict:
    """Headline ratios from the rows present (speed-ups are time ratios measured in this run)."""
    s: dict = {}
    lat = {(r["method"], r["slot"]): r for r in d.get("latency", {}).values() if "run_s" in r}
    tor = {(r["impl"], r["slot"]): r for r in d.get("torch", {}).values() if "run_s" in r}
    for slot in ("small", "mid", "large"):
        dense = lat.get(("dense", slot))
        frames = next((r["frames"] for (m, sl), r in lat.items() if sl == slot), None)
        if frames is None:
            continue
        tag = f"{frames}f"
        if dense:
            for m in ("fastvggt", "httm"):
                if (m, slot) in lat:
                    est = " (dense estimated)" if dense.get("estimated") else ""
                    s[f"{tag} {m} vs jax dense{est}"] = dense["run_s"] / lat[(m, slot)]["run_s"]
        tv = tor.get(("vggt", slot))
        if tv:
            for m in ("dense", "fastvggt", "httm"):
                if (m, slot) in lat:
                    s[f"{tag} jax {m} vs torch VGGT"] = tv["run_s"] / lat[(m, slot)]["run_s"]
        tf = tor.get(("fastvggt", slot))
        if tf and ("httm", slot) in lat:
            s[f"{tag} jax httm vs torch FastVGGT"] = tf["run_s"] / lat[("httm", slot)]["run_s"]
    split = d.get("split", {})
    if "ratio_matching_aggregation_to_attention" in split:
        s["layer split (matching + aggregation) / attention"] = split["ratio_matching_aggregation_to_attention"]
        s["layer split target <= 0.05 met"] = split["ratio_matching_aggregation_to_attention"] <= 0.05
    for key, row in d.get("offload", {}).items():
        st, ref = row.get("staged", {}), row.get("on_device") or row.get("staged", {}).get("on_device")
        if "run_s" in st and ref and "run_s" in ref:
            s[f"{key} staged host offload vs on the device (time ratio)"] = st["run_s"] / ref["run_s"]
    for key, row in d.get("capacity", {}).items():
        if "ok" in row:
            s[f"{key} staged host offload ran"] = row["ok"]
    corr = d.get("correctness", {})
    s["correctness ok"] = all(v.get("ok", False) for v in corr.values() if isinstance(v, dict)) if corr else None
    return s
