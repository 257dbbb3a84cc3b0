"""Fusion's epoch clock and the assembler under it (issue 15.2): no single message moves
"now". Pure library objects on synthetic arrival times (the real-process version is
tests/integration/test_fusion_faults.py)."""

from __future__ import annotations

import time

import numpy as np

from toatrack.model import ToaSample
from toatrack.services.fusion import EpochAssembler, FusionClock
from toatrack.services.fusion.assembler import HOLD_EPOCHS
from toatrack.services.fusion.node import STALL_S, StallWatch

WALL = 0.2  # 5x Example 1
T0 = 1000.0
ANCHORS = [f"anchor/{i}" for i in range(15)]
MOBILE = "mobile/0"


def sample(rec: str, emi: str = "target/0") -> ToaSample:
    pos = np.array([float(rec.split("/")[1]), 0.0]) if rec.startswith("anchor") else None
    return ToaSample(rec, emi, 1.0, pos)


def arrival(j: int, i: int) -> float:
    return T0 + j * WALL + 0.001 * (i + 1)


def feed_epoch(asm: EpochAssembler, j: int) -> list[str]:
    out = []
    for i, a in enumerate(ANCHORS):
        out.append(asm.add(j, sample(a), arrival(j, i)))
        out.append(asm.add(j, sample(a, MOBILE), arrival(j, i)))
    out.append(asm.add(j, sample(MOBILE), arrival(j, 15)))
    return out


def assembler(clock: bool = True, backfill: bool = False) -> EpochAssembler:
    return EpochAssembler(0.4 * WALL, [MOBILE], anchors=ANCHORS,
                          clock=FusionClock(WALL) if clock else None, backfill=backfill)


def run(asm: EpochAssembler, epochs: range, inject=None) -> list:
    closed = []
    for j in epochs:
        if inject is not None:
            inject(asm, j)
        feed_epoch(asm, j)
        closed += asm.due(arrival(j, 16) + 0.5 * WALL)
    return closed


def forged_at(k: int, ahead: int):
    """A well-formed sample of anchor/3 for epoch k + ahead, sent at epoch k."""
    def inject(asm, j):
        if j == k:
            inject.verdict = asm.add(j + ahead, sample("anchor/3"), arrival(j, 3) - 0.01)
    inject.verdict = None
    return inject


def test_the_clock_comes_from_a_quorum_and_one_anchor_cannot_move_it():
    c = FusionClock(WALL)
    c.quorum = 8
    for i in range(7):
        c.observe(ANCHORS[i], 10, arrival(10, i))
    assert c.epoch_at(arrival(10, 0)) is None  # below the quorum: no clock yet
    c.observe(ANCHORS[7], 10, arrival(10, 7))
    assert c.epoch_at(arrival(10, 0)) == 10 and c.epoch_at(T0 + 12.4 * WALL) == 12
    t0 = c.t0()
    c.observe("anchor/3", 40, arrival(10, 3))  # "epoch 40 arrived now": t0 30 epochs earlier
    assert abs(c.t0() - t0) < 0.002  # one rank of the median
    # late samples (a stall, a burst) never move it: each anchor's smallest offset counts
    for i in range(8):
        c.observe(ANCHORS[i], 11, arrival(11, i) + 3.0)
    assert abs(c.t0() - t0) < 0.002


def test_one_future_dated_sample_predicts_no_epoch():
    """The issue's attack: at epoch 15 a well-formed Toa of anchor/3 for epoch 45 (and one
    for 75, far ahead but inside the window). Without the clock it closed epochs 15..44
    empty (predicted) and the real samples of those epochs were late; with it the sample
    is dropped as ahead and counted, and every epoch closes complete."""
    for ahead in (30, 60):
        asm = assembler()
        inject = forged_at(15, ahead)
        closed = run(asm, range(30), inject)
        assert inject.verdict == "ahead" and asm.ahead_dropped == 1
        assert [c.epoch for c in closed] == list(range(30))
        assert {c.reason for c in closed} == {"complete"} and asm.late == 0
    # the same without the clock: the bug this guards against
    asm = assembler(clock=False)
    closed = run(asm, range(30), forged_at(15, 30))
    assert sum(c.reason == "empty" for c in closed) >= 10 and asm.late > 100


def test_a_forged_first_sample_does_not_start_the_epochs():
    """Before the clock runs (the first samples of a run), a forged sample is held; once a
    quorum has reported, the pending epochs too far ahead are dropped and the epochs start
    where the anchors are."""
    asm = assembler()
    assert asm.add(40, sample("anchor/3"), arrival(0, 0) - 0.01) == "accepted"
    closed = run(asm, range(5))
    assert [c.epoch for c in closed] == list(range(5))
    assert asm.ahead_dropped == 1 and 40 not in asm.pending


def test_an_old_replayed_sample_does_not_reopen_the_past():
    """A fusion that starts at epoch 30 and first hears a replay of epoch 2: the epochs
    start at most BACKLOG_EPOCHS behind the clock, not at 2 (28 empty epochs)."""
    asm = assembler()
    asm.add(2, sample("anchor/5"), arrival(30, 0) - 0.001)
    closed = run(asm, range(30, 34))
    assert closed[0].epoch >= 28 and [c.epoch for c in closed][-1] == 33
    assert sum(c.reason == "empty" for c in closed) <= 2


def test_a_sample_a_little_ahead_is_held_until_its_time():
    asm = assembler()
    run(asm, range(5))
    j = 5 + HOLD_EPOCHS
    assert asm.add(j, sample("anchor/0"), arrival(5, 0)) == "accepted"
    assert asm.ahead_held == 1
    # its epoch does not close before the clock reaches it, whatever its deadline says
    assert [c.epoch for c in asm.due(arrival(5, 16) + 0.5 * WALL)] == []
    closed = run(asm, range(5, j + 1))
    assert [c.epoch for c in closed] == list(range(5, j + 1))
    assert all(c.reason == "complete" for c in closed)


def test_a_gap_asks_the_store_once_and_its_samples_fill_it():
    """Epochs nobody's samples reached (fusion stopped, its link cut): before closing them
    empty the assembler asks for the store's samples (want_backfill); those fill the gap,
    stamped with their senders' times (no deadline wait), their duplicates uncounted."""
    asm = assembler(backfill=True)
    run(asm, range(5))
    feed_epoch(asm, 9)  # 5..8 never came
    assert asm.due(arrival(9, 16) + 0.5 * WALL) == [] and asm.want_backfill == 5
    for j in range(5, 10):
        for i, a in enumerate(ANCHORS):
            for e in ("target/0", MOBILE):
                asm.add(j, sample(a, e), stamp=arrival(j, i))
        asm.add(j, sample(MOBILE), stamp=arrival(j, 15))
    asm.backfilled(9)
    closed = asm.due(arrival(9, 16) + 0.5 * WALL)
    assert [(c.epoch, c.reason) for c in closed] == [(j, "complete") for j in range(5, 10)]
    assert asm.duplicates == 0 and asm.late == 0 and closed[0].stored == 31
    # a later gap the store cannot fill: asked again (a new gap), then closed empty
    feed_epoch(asm, 12)
    assert asm.due(arrival(12, 16) + 0.5 * WALL) == [] and asm.want_backfill == 10
    asm.backfilled(12)
    closed = asm.due(arrival(12, 16) + 0.5 * WALL)
    assert [c.reason for c in closed] == ["empty", "empty", "complete"]


def test_the_stall_watch_sees_its_own_process_stopped():
    import threading

    w = StallWatch(threading.Event())
    assert w.check() is None and not w.stalled_within(1.0)
    time.sleep(STALL_S + 0.1)  # the watch's thread was not ticking: as under SIGSTOP
    assert w.stalled_within(1.0)
    gap = w.check()
    assert gap is not None and gap > STALL_S and w.stalled_within(1.0)
