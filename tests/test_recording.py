"""toatrack.recording: real .rrd files written, closed (or killed) and read back; no mocks."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from toatrack.model import Estimate, VelocityCommand
from toatrack.recording import (
    RunRecording,
    optimize,
    read_entities,
    read_events,
    read_static_entities,
    verify,
    world_path,
)

N_ANCHORS = 4
MOBILES = ("mobile/0", "mobile/1")


def _rows(path: Path, entity: str) -> int:
    """Number of temporal rows an entity has in the file."""
    return sum(c.num_rows for c in RrdReader(str(path)).stream()
               if c.entity_path.lstrip("/") == entity and not c.is_static)


def _column(path: Path, entity: str, column: str) -> list:
    """All temporal values of one column of an entity (one-element batches unwrapped)."""
    out = []
    for c in RrdReader(str(path)).stream():
        if c.entity_path.lstrip("/") == entity and not c.is_static:
            rb = c.to_record_batch()
            if column in rb.schema.names:
                out += rb.column(column).to_pylist()
    return [v[0] if isinstance(v, list) and len(v) == 1 else v for v in out]


def _synthetic_run(rec: RunRecording, epochs: int, dim: int = 2, t0: float = 1.7e9) -> None:
    rng = np.random.default_rng(0)
    rec.log_anchors({f"anchor/{i}": rng.uniform(-10, 10, dim) for i in range(N_ANCHORS)})
    mob = {m: np.array([-8.0, -8.0 + 6 * k, 1.0][:dim]) for k, m in enumerate(MOBILES)}
    for j in range(epochs):
        wall = t0 + 0.1 * j
        target = np.array([-5 + 0.5 * j, 2 * math.sin(0.3 * j), 0.5][:dim])
        rec.log_truth(j, "target/0", target, np.zeros(dim), wall_time=wall)
        for m, p in mob.items():
            rec.log_truth(j, m, p, np.zeros(dim), wall_time=wall)
        for i in range(N_ANCHORS):
            for emitter in ("target/0", *MOBILES):
                rec.log_toa(j, f"anchor/{i}", emitter, j + 0.1 * i, late=(i == 1 and j == 2),
                            wall_time=wall)
        for m in MOBILES:
            rec.log_toa(j, m, "target/0", j + 0.5, wall_time=wall)
        est = Estimate(
            epoch=j, position=target + 0.1, velocity=np.zeros(dim),
            mobiles={m: p - 0.05 for m, p in mob.items()}, estimator="wmma",
            status="degraded" if j == 1 else "ok", missing=["anchor/1"] if j == 1 else [],
            n_toa=14, solve_s=0.01,
        )
        rec.log_estimate(j, est, latency_s=0.003, wall_time=wall)
        for m, p in mob.items():
            d = est.position - est.mobiles[m]
            v = 0.5 * d / np.linalg.norm(d)
            rec.log_command(j, VelocityCommand(mobile=m, velocity=v, mode="capture",
                                               range_estimate=float(np.linalg.norm(d))),
                            wall_time=wall)
            mob[m] = p + v


def _expected_per_epoch() -> list[str]:
    names = ["world/target/truth", "world/target/truth_trail", "world/target/estimate",
             "world/target/estimate_trail", "world/target/capture_zone", "metrics/error/target",
             "metrics/latency/fusion", "metrics/solve_time/wmma", "metrics/n_toa"]
    for k in range(len(MOBILES)):
        names += [f"world/mobile/{k}/truth", f"world/mobile/{k}/truth_trail",
                  f"world/mobile/{k}/estimate", f"world/mobile/{k}/estimate_trail",
                  f"world/mobile/{k}/command", f"metrics/error/mobile/{k}",
                  f"metrics/range/{k}", f"metrics/range/true/{k}",
                  f"toa/mobile/{k}/target/0"]
    for i in range(N_ANCHORS):
        names += [f"toa/anchor/{i}/{e}" for e in ("target/0", *MOBILES)]
    return names


def test_synthetic_run_has_every_entity_at_every_epoch(tmp_path):
    path = tmp_path / "run.rrd"
    epochs = 6
    with RunRecording("test-run", path, dimension=2, capture_radius=0.5) as rec:
        _synthetic_run(rec, epochs)
    assert rec.closed
    verify(path)
    ents = read_entities(path)
    want = set(range(epochs))
    for name in _expected_per_epoch():
        assert ents.get(name) == want, (name, ents.get(name))
    # static anchors, no temporal rows
    assert ents["world/anchors"] == set()
    assert "world/anchors" in read_static_entities(path)
    assert _rows(path, "world/anchors") == 0
    # the status: one events line for the degraded epoch 1, one for "back to ok" at 2
    events = _column(path, "events", "TextLog:text")
    assert any("epoch 1: estimate degraded" in t and "anchor/1" in t for t in events), events
    assert any("epoch 2: status back to ok" in t for t in events), events
    assert any("late TOA from anchor/1" in t for t in events), events
    assert ents["metrics/late_samples"] == {2}
    # both timelines on temporal rows; wall clock as given
    assert sorted(_column(path, "metrics/error/target", "epoch")) == list(range(epochs))
    times = _column(path, "metrics/error/target", "time")
    assert len(times) == epochs and all(t is not None for t in times)


def test_optimize_keeps_the_content(tmp_path):
    path = tmp_path / "opt.rrd"
    with RunRecording("test-opt", path, capture_radius=0.5) as rec:
        _synthetic_run(rec, 4)
    before = read_entities(path)
    optimize(path)
    verify(path)
    assert read_entities(path) == before
    assert "world/anchors" in read_static_entities(path)
    assert RrdReader(str(path)).blueprints(), "the default blueprint survives"


def test_errors_against_truth(tmp_path):
    """Error = |estimate - truth|: truth given, logged earlier, or arriving after."""
    path = tmp_path / "err.rrd"
    with RunRecording("test-err", path) as rec:
        # epoch 0: truth passed explicitly
        e0 = Estimate(epoch=0, position=np.array([3.0, 4.0]), velocity=np.zeros(2),
                      mobiles={"mobile/0": np.array([1.0, 1.0])}, estimator="mma")
        rec.log_estimate(0, e0, truth_target=[0.0, 0.0], truth_mobiles={"mobile/0": [1.0, 2.0]})
        # epoch 1: truth logged before
        rec.log_truth(1, "target/0", [0.0, 0.0], [0.0, 0.0])
        rec.log_estimate(1, Estimate(epoch=1, position=np.array([0.0, 2.0]),
                                     velocity=np.zeros(2), mobiles={}, estimator="mma"))
        # epoch 2: truth arrives after the estimate
        rec.log_estimate(2, Estimate(epoch=2, position=np.array([6.0, 8.0]),
                                     velocity=np.zeros(2), mobiles={}, estimator="mma"))
        rec.log_truth(2, "target/0", [0.0, 0.0], [0.0, 0.0])
        # epoch 3: never any truth -> no error row
        rec.log_estimate(3, Estimate(epoch=3, position=np.array([1.0, 1.0]),
                                     velocity=np.zeros(2), mobiles={}, estimator="mma"))
    verify(path)
    epochs = _column(path, "metrics/error/target", "epoch")
    values = _column(path, "metrics/error/target", "Scalars:scalars")
    assert dict(zip(epochs, values, strict=True)) == pytest.approx({0: 5.0, 1: 2.0, 2: 10.0})
    assert _column(path, "metrics/error/mobile/0", "Scalars:scalars") == [1.0]
    # no latency given -> no latency series; solve time always
    ents = read_entities(path)
    assert "metrics/latency/fusion" not in ents
    assert ents["metrics/solve_time/mma"] == {0, 1, 2, 3}
    # without wall_time there is no `time` timeline
    assert set(_column(path, "metrics/error/target", "time")) <= {None}


def test_late_events_are_rate_limited(tmp_path):
    path = tmp_path / "late.rrd"
    with RunRecording("test-late", path, late_event_every=10) as rec:
        for j in range(30):
            for _ in range(5):
                rec.log_toa(j, "anchor/7", "target/0", float(j), late=True)
        rec.log_event("bye", level="warning")
    ents = read_entities(path)
    assert ents["toa/anchor/7/target/0"] == set(range(30))
    assert _rows(path, "toa/anchor/7/target/0") == 150
    texts = read_events(path)
    assert texts == _column(path, "events", "TextLog:text")
    late = [t for t in texts if "late TOA" in t]
    assert len(late) == 3, late  # epochs 0, 10, 20
    assert "+49 more not shown" in late[1]
    assert "bye" in texts and ents["events"] == {0, 10, 20, 29}
    assert _column(path, "metrics/late_samples", "Scalars:scalars")[-1] == 150.0


def test_dimension_3(tmp_path):
    path = tmp_path / "run3.rrd"
    with RunRecording("test-3d", path, dimension=3, capture_radius=0.5) as rec:
        _synthetic_run(rec, 3, dim=3)
    verify(path)
    ents = read_entities(path)
    for name in _expected_per_epoch():
        if name != "world/target/capture_zone":  # drawn in 2-D only
            assert ents.get(name) == {0, 1, 2}, name
    cols = {c for ch in RrdReader(str(path)).stream()
            if ch.entity_path == "/world/target/truth" for c in ch.to_record_batch().schema.names}
    assert "Points3D:positions" in cols
    with pytest.raises(ValueError):
        RunRecording("bad", tmp_path / "bad.rrd", dimension=4)


def test_close_is_idempotent_and_later_calls_are_ignored(tmp_path):
    path = tmp_path / "idem.rrd"
    rec = RunRecording("test-idem", path)
    rec.log_truth(0, "target/0", [1.0, 2.0], [0.0, 0.0])
    rec.close()
    rec.close()
    rec.log_truth(1, "target/0", [1.0, 2.0], [0.0, 0.0])  # no-op, no error
    rec.log_event("ignored")
    verify(path)
    assert read_entities(path)["world/target/truth"] == {0}
    assert world_path("mobile/3") == "world/mobile/3" and world_path("target/0") == "world/target"


def test_verify_rejects_a_broken_file(tmp_path):
    path = tmp_path / "ok.rrd"
    with RunRecording("test-broken", path) as rec:
        _synthetic_run(rec, 2)
    data = path.read_bytes()
    broken = tmp_path / "broken.rrd"
    broken.write_bytes(data[: len(data) // 2] + b"\x00garbage" * 64)
    with pytest.raises(RuntimeError, match="rerun rrd verify"):
        verify(broken)


CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from toatrack.model import Estimate
    from toatrack.recording import RunRecording, install_close_on_signal

    rec = RunRecording("test-sigterm", sys.argv[1], capture_radius=0.5)
    install_close_on_signal(rec)
    rec.log_anchors({"anchor/0": [0.0, 0.0], "anchor/1": [5.0, 0.0]})
    try:
        for j in range(100000):
            p = np.array([0.1 * j, 1.0])
            rec.log_truth(j, "target/0", p, [0.1, 0.0], wall_time=time.time())
            rec.log_toa(j, "anchor/0", "target/0", 1.0 + j, wall_time=time.time())
            rec.log_estimate(j, Estimate(epoch=j, position=p + 0.1, velocity=np.zeros(2),
                                         mobiles={"mobile/0": np.zeros(2)}, estimator="wmma"))
            print(j, flush=True)
            time.sleep(0.02)
    finally:
        print("finally", flush=True)
    """
)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_mid_run_leaves_a_complete_file(tmp_path, sig):
    path = tmp_path / "killed.rrd"
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    proc = subprocess.Popen([sys.executable, str(script), str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ})
    try:
        logged = -1
        deadline = time.monotonic() + 60  # a loaded machine starts Python slowly
        while logged < 8 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            logged = int(line)
        if logged < 8:  # kill first: reading its stderr while it still writes would hang
            proc.kill()
            pytest.fail(f"the child logged {logged + 1} epochs: {proc.communicate()[1]}")
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "finally" in out, err  # the handler raised, so finally blocks ran
    assert proc.returncode == (128 + sig if sig == signal.SIGTERM else -sig), (proc.returncode, err)
    verify(path)
    ents = read_entities(path)
    for name in ("world/target/truth", "world/target/estimate", "metrics/error/target",
                 "toa/anchor/0/target/0", "world/mobile/0/estimate"):
        assert set(range(logged + 1)) <= ents[name], name
    assert ents["world/anchors"] == set()


def test_exit_without_close(tmp_path):
    """A process that never calls close() still exits promptly (atexit closes the file)
    and leaves a valid recording with every row it logged."""
    path = tmp_path / "noclose.rrd"
    script = tmp_path / "noclose.py"
    script.write_text(textwrap.dedent(
        """
        import sys
        import numpy as np
        from toatrack.model import Estimate
        from toatrack.recording import RunRecording

        rec = RunRecording("test-noclose", sys.argv[1])
        for j in range(50):
            rec.log_toa(j, "anchor/0", "target/0", float(j), wall_time=1.7e9 + j)
            rec.log_truth(j, "target/0", [j, 0.0], [1.0, 0.0])
            rec.log_estimate(j, Estimate(epoch=j, position=np.array([j, 0.5]),
                                         velocity=np.zeros(2), mobiles={}, estimator="wmma"))
        # no close(): interpreter exit must finish the file and not hang
        """
    ))
    proc = subprocess.run([sys.executable, str(script), str(path)], capture_output=True,
                          text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    verify(path)
    ents = read_entities(path)
    assert ents["toa/anchor/0/target/0"] == set(range(50))
    assert _rows(path, "toa/anchor/0/target/0") == 50
    assert ents["metrics/error/target"] == set(range(50))
    assert set(_column(path, "metrics/error/target", "Scalars:scalars")) == {0.5}
    # the TOAs had wall clocks, the estimates had none
    assert None not in _column(path, "toa/anchor/0/target/0", "time")
    assert set(_column(path, "world/target/estimate", "time")) <= {None}
