"""The runner's verdict (issue 15 item 2): a run whose estimates were disrupted never ends
as a silent exit 0 "completed"; the start-up deadline scales with the run and the load;
the runner's modules stay small (issue 17 item 5)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from toatrack import launch
from toatrack.launch.plan import default_start_timeout
from toatrack.launch.report import disruption

LAUNCH_DIR = Path(launch.__file__).parent


class _Proc:
    def __init__(self, rc: int):
        self.rc, self.pid, self.returncode = rc, 0, rc

    def poll(self) -> int:
        return self.rc

    def wait(self, timeout: float | None = None) -> int:
        return self.rc


@pytest.fixture
def finished(tmp_path):
    """A runner whose run went through (no process started): every epoch estimated."""
    r = launch.Runner("example1", run_id="verdict", out=tmp_path, epochs=20, log=None)
    r.children["target"].proc = _Proc(0)
    r.estimates = {j: None for j in range(20)}  # type: ignore[misc]
    r.t_ready = r.t_start = 1.0
    yield r
    r._log_file.close()


def summary(**counts: int) -> dict:
    return {"epochs_estimated": 20, "status_counts": {"ok": 20, **counts}}


def test_a_clean_run_exits_0(finished):
    finished.fusion_status = {"last_epoch": 19, "estimated": 20, "disrupted": 0,
                              "clock": {"epoch": 19, "ahead": {"held": 0, "dropped": 0}}}
    v = finished.verdict(summary())
    assert (v.status, v.code, v.line, v.disrupted) == ("completed", launch.EXIT_OK, "", None)


def test_disrupted_estimates_exit_4_and_say_why(finished):
    finished.fusion_status = {"last_epoch": 19, "estimated": 20, "disrupted": 7,
                              "clock": {"epoch": 19, "ahead": {"held": 0, "dropped": 1}}}
    v = finished.verdict(summary(predicted=5))
    assert v.code == launch.EXIT_DISRUPTED == 4 and v.status == "completed"
    assert "fusion counts 7 epochs disrupted" in v.line and "5 epochs only predicted" in v.line
    assert "1 dropped" in v.line and v.reason.startswith("estimates disrupted: ")
    rec = finished.record(v.status, v.reason, v.code, disrupted=v.disrupted)
    assert rec["disrupted"]["epochs"] == 7 and rec["exit_status"] == 4


def test_predicted_epochs_disrupt_a_run_even_without_fusions_count(finished):
    finished.fusion_status = {"last_epoch": 19, "estimated": 20}  # a fusion without it
    assert finished.verdict(summary(predicted=2)).code == launch.EXIT_DISRUPTED
    # the summary's own copy of fusion's health counts too
    v = finished.verdict({**summary(), "fusion": {"disrupted": 3}})
    assert v.code == launch.EXIT_DISRUPTED and "3 epochs disrupted" in v.line


def test_samples_ahead_of_the_clock_are_named_but_disrupt_nothing(finished):
    finished.fusion_status = {"last_epoch": 19, "estimated": 20, "disrupted": 0,
                              "clock": {"ahead": {"dropped": 1}}}
    v = finished.verdict(summary())
    assert v.code == launch.EXIT_OK and "1 dropped" in v.line


def test_incomplete_wins_and_a_restart_is_3(finished):
    finished.incidents.append({"kind": "died", "process": "anchor-3"})
    finished.fusion_status = {"last_epoch": 19, "estimated": 20, "disrupted": 0}
    assert finished.verdict(summary()).code == launch.EXIT_RESTARTED
    finished.failure = "the target did not emit all 20 epochs"
    v = finished.verdict(summary(predicted=3))
    assert (v.status, v.code) == ("incomplete", launch.EXIT_INCOMPLETE)


def test_disruption_reads_bad_health_without_failing():
    assert disruption({"disrupted": "many", "clock": "x"}, {"status_counts": None}) is None
    assert disruption({"disrupted": True}, None)["epochs"] == 1


def test_start_up_deadline_scales_with_processes_and_load():
    assert default_start_timeout(21, load=0.5, cpus=2) == 62
    assert default_start_timeout(6, load=0.5, cpus=2) < default_start_timeout(21, 0.5, 2)
    assert default_start_timeout(21, load=20.0, cpus=2) == 8 * 62  # capped
    assert default_start_timeout(21, load=6.0, cpus=2) == 3 * 62


def test_the_start_up_deadline_reaches_every_waiting_service(tmp_path):
    r = launch.Runner("example1", run_id="deadline", out=tmp_path, log=None,
                      start_timeout=45)
    try:
        for name, c in r.children.items():
            flags = c.argv
            if c.spec.relays:
                assert "--wait-timeout" not in flags
            else:
                assert flags[flags.index("--wait-timeout") + 1] == "45", name
        assert r.children["anchor-3"].argv[-4:] == ["--wait-timeout", "45", "--id", "3"]
    finally:
        r._log_file.close()


def test_the_runner_modules_are_small_and_simple():
    for path in LAUNCH_DIR.glob("*.py"):
        text = path.read_text()
        assert len(text.splitlines()) <= 300, path.name
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                args = [*node.args.posonlyargs, *node.args.args, *node.args.kwonlyargs]
                missing = [a.arg for a in args if a.annotation is None
                           and a.arg not in ("self", "cls")]
                assert not missing and node.returns is not None, (path.name, node.name)


def test_the_catalogue_and_the_summary_name_a_disruption(tmp_path, finished, capsys):
    import json

    from toatrack import cli
    from toatrack.console import plain_summary

    finished.fusion_status = {"last_epoch": 19, "estimated": 20, "disrupted": 4}
    v = finished.verdict(summary(predicted=2))
    rec = finished.record(v.status, v.reason, v.code, disrupted=v.disrupted)
    d = tmp_path / "cat" / "r-dis"
    d.mkdir(parents=True)
    (d / "launch.json").write_text(json.dumps({**rec, "run": "r-dis"}))
    (d / "summary.json").write_text(json.dumps({**summary(predicted=2), "run": "r-dis",
                                                "epochs": 20, "epochs_truth": 20}))
    assert cli.main(["runs", str(tmp_path / "cat")]) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("r-dis"))
    assert "completed: estimates disrupted: fusion counts 4 epochs disrupted" in line
    text = plain_summary(summary(predicted=2), rec)
    assert "status            completed: estimates disrupted: " in text


def test_late_samples_alone_disrupt_nothing():
    """A few samples after their deadline (a loaded host) degrade their epochs, counted by
    reason, but do not make a normal run exit 4; held, empty or predicted epochs do."""
    from types import SimpleNamespace

    from toatrack.services.fusion.core import FusionCore

    core = SimpleNamespace(disrupted={"late": 3}, NOT_DISRUPTING=FusionCore.NOT_DISRUPTING)
    assert FusionCore.disrupted_epochs(core) == 0  # type: ignore[arg-type]
    core.disrupted = {"late": 3, "gated": 2, "predicted": 1}
    assert FusionCore.disrupted_epochs(core) == 3  # type: ignore[arg-type]
