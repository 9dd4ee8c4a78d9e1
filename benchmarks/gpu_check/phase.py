"""One phase process: runs its items one after another under the budget; each item's result, skip reason or
error goes into the JSON as soon as the item ends."""

from __future__ import annotations

import pathlib
import time
import traceback

from benchmarks.gpu_check.plan import ESTIMATE_S, GPU, SMOKE, SMOKE_SKIP
from benchmarks.gpu_check.report import Report, log
from benchmarks.gpu_check.weights import work_dir


class Phase:
    """Runs items of one phase in this process; results go straight into the JSON. An item's handler takes the
    item's name ("latency:httm:small") and returns None, or a string saying why the item cannot run here."""

    def __init__(self, args):
        self.args = args
        self.smoke = args.smoke
        self.scale = SMOKE if args.smoke else GPU
        self.out = pathlib.Path(args.out_dir)
        self.rep = Report(self.out)
        self.deadline = args.deadline or (time.time() + args.budget_s)
        self.work = work_dir(args)
        self.work.mkdir(parents=True, exist_ok=True)

    def left(self) -> float:
        return self.deadline - time.time()

    def run(self, items, handlers) -> int:
        errors = 0
        for item in items:
            kind = item.split(":")[0]
            if self.smoke and item in SMOKE_SKIP:
                self.rep.skip(item, SMOKE_SKIP[item])
                continue
            need = 0 if self.smoke else ESTIMATE_S.get(item, 10)
            if self.left() < need:
                self.rep.skip(item, f"budget: needs ~{need} s on an H100, {self.left():.0f} s left")
                log(f"skip {item}: budget")
                continue
            log(f"item {item}")
            t = time.time()
            try:
                reason = handlers[kind](item)
                if isinstance(reason, str):  # an item that cannot run here says why
                    self.rep.skip(item, reason)
                    log(f"skip {item}: {reason}")
            except Exception as err:  # recorded; the phase goes on with the next item
                traceback.print_exc()
                errors += 1
                with self.rep.edit() as data:
                    data.setdefault("errors", {})[item] = f"{type(err).__name__}: {err}"[:3000]
            with self.rep.edit() as data:
                data.setdefault("done", []).append(item)
                data.setdefault("item_wall_s", {})[item] = round(time.time() - t, 2)
        return 1 if errors else 0
