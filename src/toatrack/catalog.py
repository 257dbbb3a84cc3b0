"""The catalogue of past runs: `toatrack runs [DIR]` and `toatrack show RUN`.

Reads only what `toatrack launch` writes in each run directory: `summary.json` (the
recorder's figures), `launch.json` (the runner's record: status and reason, start time,
restarts) and the `.rrd`. A run without `launch.json` (older, or a recorder started by
hand or by compose) gets its status from the summary alone."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from .console import _f

RECORD = "launch.json"
SUMMARY = "summary.json"
MIN_ESTIMATED = 0.95  # launch.MIN_ESTIMATED (not imported: launch pulls in Zenoh)


class CatalogError(Exception):
    """A missing or damaged run or catalogue directory (one line for the user)."""


def _read_json(path: Path) -> dict | None:
    """The file's object; None when absent; CatalogError when unreadable."""
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CatalogError(f"{path.name} unreadable ({type(exc).__name__}: "
                           f"{str(exc).splitlines()[0][:80]})") from None
    if not isinstance(data, dict):
        raise CatalogError(f"{path.name} unreadable (not a JSON object)")
    return data


@dataclass
class RunEntry:
    """One run directory as the catalogue sees it."""

    path: Path
    summary: dict | None
    record: dict | None
    problem: str = ""  # why the directory is damaged ("" when readable)

    @property
    def id(self) -> str:
        return ((self.summary or {}).get("run") or (self.record or {}).get("run")
                or self.path.name)

    @property
    def date(self) -> str:
        started = (self.record or {}).get("started")
        if started:
            return str(started)[:16].replace("T", " ")
        try:
            t = min(p.stat().st_mtime for p in self.path.iterdir())
        except (OSError, ValueError):
            t = self.path.stat().st_mtime
        return time.strftime("%Y-%m-%d %H:%M", time.localtime(t))

    @property
    def sort_key(self) -> str:
        return f"{self.date} {self.id}"

    def status(self) -> str:
        """completed, or incomplete with the reason (or damaged, running)."""
        if self.problem:
            return f"damaged: {self.problem}"
        rec, s = self.record or {}, self.summary
        if rec.get("status") == "running":
            return "incomplete: the runner did not finish (killed?)"
        if rec.get("status"):
            if rec["status"] == "completed":
                dis = rec.get("disrupted")
                return ("completed" + (" (restarts)" if rec.get("restarts") else "")
                        + (f": {rec.get('reason')}" if isinstance(dis, dict)
                           and dis.get("estimates") and rec.get("reason") else ""))
            return f"incomplete: {rec.get('reason') or 'no reason recorded'}"
        if s is None:
            return "incomplete: no summary.json"
        n, epochs = s.get("epochs_estimated"), s.get("epochs")
        truth = s.get("epochs_truth")
        if not isinstance(epochs, int) or not isinstance(n, int):
            return "unknown: the summary names no epoch count"
        if isinstance(truth, int) and truth < epochs:
            return f"incomplete: the target emitted {truth} of {epochs} epochs"
        if n < MIN_ESTIMATED * epochs:
            return f"incomplete: only {n} of {epochs} epochs estimated"
        return "completed"


def read_run(path: Path) -> RunEntry:
    """A run directory's entry; CatalogError when it is not a run directory at all."""
    path = Path(path)
    if not path.is_dir():
        raise CatalogError(f"no run directory {path}")
    problems = []
    summary = record = None
    try:
        summary = _read_json(path / SUMMARY)
    except CatalogError as exc:
        problems.append(str(exc))
    try:
        record = _read_json(path / RECORD)
    except CatalogError as exc:
        problems.append(str(exc))
    if summary is None and record is None and not problems:
        if not any(path.glob("*.rrd")):
            raise CatalogError(f"{path} is not a run directory (no {SUMMARY}, {RECORD} or "
                               ".rrd)")
    return RunEntry(path, summary, record, "; ".join(problems))


def scan(directory: Path | str) -> list[RunEntry]:
    """Every run directory under `directory`, oldest first."""
    d = Path(directory)
    if not d.is_dir():
        raise CatalogError(f"no runs directory {d}")
    out = []
    for sub in sorted(p for p in d.iterdir() if p.is_dir()):
        try:
            out.append(read_run(sub))
        except CatalogError:
            continue  # not a run (e.g. a folder of something else)
    return sorted(out, key=lambda e: e.sort_key)


def find_run(run: str, directory: Path | str = "runs") -> RunEntry:
    """RUN as a path to a run directory (or its summary.json / .rrd), or a run id in
    `directory`."""
    p = Path(run)
    if p.is_file():
        p = p.parent
    if p.is_dir() and p != Path(directory):
        return read_run(p)
    q = Path(directory) / run
    if q.is_dir():
        return read_run(q)
    raise CatalogError(f"no run {run!r} (neither a directory nor a run in {directory}/; "
                       f"`toatrack runs {directory}` lists them)")


def rows(entries: list[RunEntry]) -> list[tuple[str, ...]]:
    out: list[tuple[str, ...]] = []
    for e in entries:
        s, rec = e.summary or {}, e.record or {}
        est = (s.get("fusion") or {}).get("estimator") or rec.get("estimator") or "-"
        n, total = s.get("epochs_estimated"), s.get("epochs") or rec.get("epochs")
        epochs = f"{n if n is not None else '-'}/{total if total is not None else '-'}"
        cap = s.get("capture_epoch")
        out.append((e.id, e.date, str(s.get("scenario") or rec.get("scenario") or "-"), est,
                    epochs, _f(s.get("target_rmse_m"), "", 3), "-" if cap is None else str(cap),
                    e.status()))
    return out


HEAD = ("run", "date", "scenario", "estimator", "epochs", "target RMSE m", "capture",
        "status")


def print_runs(entries: list[RunEntry], out: TextIO | None = None) -> None:
    """The catalogue as a table: rich on a terminal (fitted to its width), plain columns
    elsewhere (one run per line, greppable)."""
    out = out or sys.stdout
    table_rows = rows(entries)
    if out.isatty():
        from rich.console import Console
        from rich.table import Table

        con = Console(file=out, highlight=False)
        t = Table(box=None, padding=(0, 1), header_style="bold")
        for h in HEAD:
            t.add_column(h, no_wrap=h not in ("status",), overflow="fold",
                         justify="right" if h in ("epochs", "target RMSE m", "capture")
                         else "left")
        for r in table_rows:
            style = "green" if r[-1].startswith("completed") else "yellow"
            t.add_row(*r[:-1], f"[{style}]{r[-1]}[/]")
        con.print(t)
        return
    widths = [max(len(h), *(len(r[i]) for r in table_rows)) if table_rows else len(h)
              for i, h in enumerate(HEAD)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(HEAD, widths, strict=True)).rstrip()]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip()
              for r in table_rows]
    out.write("\n".join(lines) + "\n")


def rrd_of(entry: RunEntry) -> Path | None:
    named = (entry.summary or {}).get("rrd")
    candidates = [entry.path / f"{entry.id}.rrd", *sorted(entry.path.glob("*.rrd"))]
    if named:
        candidates.insert(1, entry.path / Path(named).name)
    return next((p for p in candidates if p.exists()), None)


def open_viewer(rrd: Path) -> subprocess.Popen:
    """The pinned viewer (the `rerun` of this environment) on the recording, detached."""
    from .recording import rerun_executable

    return subprocess.Popen([rerun_executable(), str(rrd)], stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)


def cmd_runs(args: argparse.Namespace) -> int:
    try:
        entries = scan(args.dir)
    except CatalogError as exc:
        print(f"toatrack runs: {exc}", file=sys.stderr)
        return 1
    if not entries:
        print(f"toatrack runs: no runs in {args.dir}", file=sys.stderr)
        return 0
    print_runs(entries)
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from .console import Console

    try:
        entry = find_run(args.run, args.dir)
        if entry.problem:
            raise CatalogError(f"{entry.path}: {entry.problem}")
        if entry.summary is None:
            raise CatalogError(f"{entry.path} has no {SUMMARY} (status: {entry.status()})")
    except CatalogError as exc:
        print(f"toatrack show: {exc}", file=sys.stderr)
        return 1
    record = dict(entry.record or {})
    record.setdefault("status", entry.status().split(":", 1)[0])
    if ":" in entry.status() and not record.get("reason"):
        record["reason"] = entry.status().split(":", 1)[1].strip()
    con = Console(live=False)
    con.summary(entry.summary, record)
    con.footer(entry.path, entry.summary, record)
    if args.no_viewer:
        return 0
    rrd = rrd_of(entry)
    if rrd is None:
        print(f"toatrack show: no recording (.rrd) in {entry.path}", file=sys.stderr)
        return 1
    try:
        viewer = open_viewer(rrd)
    except (FileNotFoundError, OSError) as exc:
        print(f"toatrack show: cannot start the viewer: {exc}", file=sys.stderr)
        return 1
    print(f"viewer started (pid {viewer.pid}): rerun {rrd}", file=sys.stderr)
    return 0
