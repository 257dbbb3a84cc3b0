"""The recorder's bookkeeping: truth and estimates per epoch -> summary.json (design.md §6).

A TOA sample that reaches the recorder after the estimate of its epoch did is counted late
(fusion had closed that epoch before it was sent); fusion's own late count, read from its
health queryable, is kept beside it under `fusion`."""

from __future__ import annotations

import numpy as np

from ... import messages, metrics
from ...model import TARGET_ID


class RunSummary:
    """Accumulates what the recorder saw; `summary()` gives the launch metrics block."""

    def __init__(self, run: str, mobiles: list[str], capture_radius: float,
                 epochs: int | None = None):
        self.run = run
        self.mobiles = list(mobiles)
        self.capture_radius = float(capture_radius)
        self.epochs = epochs
        self.truth: dict[str, dict[int, np.ndarray]] = {TARGET_ID: {}}
        self.truth.update({m: {} for m in self.mobiles})
        self.estimates: dict[int, messages.EstimateMsg] = {}
        self.late = 0
        self.window = messages.EPOCH_WINDOW
        self.latest = -1  # the highest epoch accepted (of any message)

    def check_epoch(self, epoch: int) -> None:
        """Accept an epoch, or raise InvalidMessage("epoch-out-of-window") if it is too far
        ahead of the latest one seen: a spoofed epoch would otherwise stretch the summary's
        per-epoch loop (and the recording's timeline) to it."""
        err = messages.out_of_window(epoch, self.latest + 1, self.window)
        if err is not None:
            raise err
        if epoch > self.latest:
            self.latest = epoch

    def on_truth(self, em: messages.Emission) -> None:
        self.truth.setdefault(em.emitter, {})[em.epoch] = np.asarray(em.position)

    def on_estimate(self, est: messages.EstimateMsg) -> None:
        self.estimates[est.epoch] = est

    def is_late(self, toa: messages.Toa) -> bool:
        late = toa.epoch in self.estimates
        self.late += late
        return late

    def truth_at(self, emitter: str, epoch: int) -> np.ndarray | None:
        return self.truth.get(emitter, {}).get(epoch)

    def summary(self, counters: dict | None = None, extra: dict | None = None) -> dict:
        target_sq, mobile_sq, solve, latency = [], [], [], []
        for j, est in sorted(self.estimates.items()):
            y = self.truth_at(TARGET_ID, j)
            if y is not None:
                target_sq.append(float(np.sum((np.asarray(est.position) - y) ** 2)))
            for m in self.mobiles:
                z = self.truth_at(m, j)
                if z is not None and m in est.mobiles:
                    mobile_sq.append(float(np.sum((np.asarray(est.mobiles[m]) - z) ** 2)))
            solve.append(est.solve_s)
            latency.append(est.latency_s)
        last = max(self.truth[TARGET_ID], default=-1)
        ranges: list[float | None] = []
        for j in range(last + 1):
            y = self.truth_at(TARGET_ID, j)
            rs = [float(np.linalg.norm(self.truth_at(m, j) - y)) for m in self.mobiles
                  if y is not None and self.truth_at(m, j) is not None]
            ranges.append(min(rs) if rs else None)
        final = next((r for r in reversed(ranges) if r is not None), None)
        block = metrics.accuracy_block(np.array(target_sq), np.array(mobile_sq),
                                       metrics.capture_epoch(ranges, self.capture_radius),
                                       final, solve)
        statuses = [e.status for e in self.estimates.values()]
        block.update({
            "latency_ms_p50": metrics.percentile_ms(latency, 50),
            "latency_ms_p99": metrics.percentile_ms(latency, 99),
            "epochs_estimated": len(self.estimates),
            "messages": {},
            "run": self.run,
            "epochs": self.epochs,
            "epochs_truth": last + 1,
            "status_counts": {s: statuses.count(s) for s in sorted(set(statuses))},
        })
        msgs = {}
        for kind, c in (counters or {}).items():
            msgs[kind] = {"received": c.get("received", 0), "late": c.get("late", 0),
                          "malformed": c.get("malformed", 0), "reasons": c.get("reasons", {})}
        fusion_late = (extra or {}).get("fusion", {}).get("late")
        if fusion_late is not None and messages.TOA in msgs:
            # fusion decides what is late (its deadline); the recorder's own view is kept
            msgs[messages.TOA]["late_at_recorder"] = msgs[messages.TOA]["late"]
            msgs[messages.TOA]["late"] = int(fusion_late)
        for kind in messages.KINDS:
            msgs.setdefault(kind, {"received": 0, "late": 0, "malformed": 0, "reasons": {}})
        block["messages"] = msgs
        block.update(extra or {})
        return block
