"""What `toatrack launch` (and `toatrack show`) print: one live display while a run goes,
warnings only for real problems, the summary table fitted to the terminal, and the last
lines naming the recording's viewer command and the run's picture.

On a terminal the live display is drawn with `rich` (a bar and one line of figures,
redrawn in place); anywhere else (CI, a pipe, a file) the output is plain lines without a
control character: a progress line now and then, `WARNING: ...` lines, `label  value`
summary lines, all greppable."""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

if TYPE_CHECKING:  # rich is imported only when a terminal draws the live display
    from rich.console import Console as RichConsole
    from rich.live import Live
    from rich.table import Table

LABEL = 17  # the plain summary's label column ("messages estimate")


def _f(x: object, unit: str = "", digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{digits}f}{unit}"
    return f"{x}{unit}"


def capture_text(summary: dict, record: dict | None = None) -> str:
    """The capture epoch, or why there is none."""
    cap = summary.get("capture_epoch")
    if cap is not None:
        return str(cap)
    record = record or {}
    radius = record.get("capture_radius")
    final = summary.get("final_range_m")
    truth = summary.get("epochs_truth")
    epochs = summary.get("epochs") or record.get("epochs")
    if final is None:
        return "- (no mobile sensor in this run)" if truth else "- (no epoch was emitted)"
    why = f"final range {final:.2f} m"
    if radius is not None:
        why += f" > capture radius {radius:g} m"
    if isinstance(truth, int) and isinstance(epochs, int) and truth < epochs:
        return f"- (not captured: the run stopped after {truth} of {epochs} epochs; {why})"
    n = truth if isinstance(truth, int) else epochs
    return f"- (not captured within the run's {n} epochs: {why})"


def summary_rows(summary: dict, record: dict | None = None) -> list[tuple[str, str]]:
    """(label, value) rows of a run's summary: the table a person reads at the end."""
    record = record or {}
    counts = summary.get("status_counts") or {}
    n, total = summary.get("epochs_estimated"), summary.get("epochs") or record.get("epochs")
    statuses = ", ".join(f"{v} {k}" for k, v in sorted(counts.items())) or "none"
    est = summary.get("fusion", {}).get("estimator") or record.get("estimator") or "?"
    rows = [
        ("run", f"{summary.get('run') or record.get('run')}  (scenario "
                f"{summary.get('scenario') or record.get('scenario')}, estimator {est}"
                + (f", {record['speed']:g}x" if isinstance(record.get("speed"), float | int)
                   else "") + ")"),
    ]
    if record.get("status"):
        rows.append(("status", record["status"] + (f": {record['reason']}"
                                                   if record.get("reason") else "")))
    rows += [
        ("epochs estimated", f"{n}/{total}  ({statuses})"),
        ("target RMSE", _f(summary.get("target_rmse_m"), " m")),
        ("mobile RMSE", _f(summary.get("mobile_rmse_m"), " m")),
        ("capture epoch", capture_text(summary, record)),
        ("final range", _f(summary.get("final_range_m"), " m", 2)),
        ("solve time", f"p50 {_f(summary.get('solve_ms_p50'), ' ms', 2)}, "
                       f"p95 {_f(summary.get('solve_ms_p95'), ' ms', 2)}"),
        ("fusion latency", f"p50 {_f(summary.get('latency_ms_p50'), ' ms', 1)}, "
                           f"p99 {_f(summary.get('latency_ms_p99'), ' ms', 1)}"),
    ]
    if record.get("startup_s") is not None:
        first = record.get("first_estimate_s")
        rows.append(("start-up", f"services ready in {record['startup_s']:.1f} s"
                     + (f", first estimate at {first:.1f} s" if first is not None else "")))
    restarts = record.get("restarts") or {}
    if restarts:
        rows.append(("restarts", ", ".join(f"{k} x{v}" for k, v in sorted(restarts.items()))))
    for kind, c in sorted((summary.get("messages") or {}).items()):
        rows.append((f"messages {kind}", f"{c.get('received')} received, {c.get('late')} late, "
                                         f"{c.get('malformed')} malformed"))
    return rows


def plain_summary(summary: dict, record: dict | None = None) -> str:
    return "\n".join(f"{label:<{LABEL}} {value}".rstrip()
                     for label, value in summary_rows(summary, record))


def picture_path(run_dir: Path) -> Path:
    return Path(run_dir) / "summary.png"


def footer_lines(run_dir: Path, summary: dict, record: dict | None = None) -> list[str]:
    """The last lines: where the recording is and how to open it, and the picture."""
    rrd = Path(run_dir) / Path(summary.get("rrd") or f"{Path(run_dir).name}.rrd").name
    png = picture_path(run_dir)
    return [f"{'recording':<{LABEL}} rerun {_near(rrd)}",
            f"{'picture':<{LABEL}} {_near(png)}" + ("" if png.exists() else "  (not written)")]


def _near(path: Path) -> str:
    """A path as short as it reads: relative to the working directory when inside it."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except (ValueError, OSError):
        return str(path)


class Console:
    """The launch console. `live`: draw the live display (a terminal) or print progress
    lines now and then (anything else); `verbose`: echo the services' log lines."""

    def __init__(self, *, live: bool = True, verbose: bool = False,
                 stream: TextIO | None = None, out: TextIO | None = None,
                 tty: bool | None = None) -> None:
        self.stream = stream or sys.stderr
        self.out = out or sys.stdout
        self.tty = self.stream.isatty() if tty is None else tty
        self.show_progress = live
        self.verbose = verbose
        self._lock = threading.Lock()
        self._live: Live | None = None
        self._rich: RichConsole | None = None
        self._title = ""
        self._last_plain = 0.0
        self._last_epoch_printed = -1
        self._phase = ""
        self._stats: dict = {}

    # -- the live display
    def begin(self, run: str, scenario: str, estimator: str, epochs: int, speed: float) -> None:
        self._title = f"{run}  {scenario} · {estimator} · {epochs} epochs at {speed:g}x"
        if not self.show_progress:
            return
        if self.tty:
            from rich.console import Console as RichConsole
            from rich.live import Live

            self._rich = RichConsole(file=self.stream, highlight=False)
            self._live = live = Live(self._render({}), console=self._rich,
                                     refresh_per_second=4, transient=False,
                                     redirect_stdout=False, redirect_stderr=False)
            live.start()
        else:
            self._plain(f"launch: {self._title.replace(' · ', ', ')}")

    @staticmethod
    def _figure_parts(s: dict) -> tuple[str, str]:
        """(the epoch counts, the current accuracy and latency)."""
        def num(key: str, unit: str, digits: int) -> str:
            v = s.get(key)
            return "-" if v is None else f"{v:.{digits}f} {unit}"

        return (f"estimated {s.get('estimated', 0)}  degraded {s.get('degraded', 0)}  "
                f"predicted {s.get('predicted', 0)}  late samples {s.get('late', 0)}",
                f"error {num('error_m', 'm', 2)}  range {num('range_m', 'm', 2)}  "
                f"latency p50 {num('latency_ms_p50', 'ms', 1)}")

    def _figures(self, s: dict) -> str:
        return "  ".join(self._figure_parts(s))

    def _render(self, s: dict) -> Table:
        from rich.progress_bar import ProgressBar
        from rich.table import Table
        from rich.text import Text

        grid = Table.grid(padding=(0, 1), expand=False)
        for _ in range(3):
            grid.add_column(no_wrap=True)
        phase = s.get("phase", "starting")
        figures = None
        if phase in ("created", "starting"):
            k, n = s.get("ready", 0), s.get("services", 0)
            grid.add_row(Text("starting", style="bold cyan"),
                         ProgressBar(total=max(n, 1), completed=k, width=30),
                         Text(f"{k}/{n} services ready  {s.get('elapsed_s', 0):.1f} s"))
        else:
            total = s.get("epochs", 1) or 1
            epoch = max(s.get("epoch", -1) + 1, 0)
            grid.add_row(Text(phase, style="bold green" if phase == "running" else "bold"),
                         ProgressBar(total=total, completed=min(epoch, total), width=30),
                         Text(f"epoch {epoch}/{total}"))
            counts, accuracy = self._figure_parts(s)
            # one line when it fits, else the counts above the accuracy (never cut)
            width = self._rich.width if self._rich is not None else 200
            joined = f"{counts}  {accuracy}"
            figures = Text(joined if len(joined) <= width else f"{counts}\n{accuracy}",
                           overflow="ellipsis", no_wrap=True)
        outer = Table.grid()
        outer.add_row(Text(self._title, style="bold"))
        outer.add_row(grid)
        if figures is not None:
            outer.add_row(figures)
        if s.get("warnings"):
            outer.add_row(Text(f"{s['warnings']} warning(s): see above and launch.log",
                               style="yellow"))
        return outer

    def update(self, stats: dict, final: bool = False) -> None:
        self._stats = stats
        if not self.show_progress:
            return
        if self._live is not None:
            self._live.update(self._render(stats))
            return
        if self.tty:
            return
        # plain lines: the phase changes, then every ~10 % of the run or 5 s, and the end
        now = time.time()
        phase = stats.get("phase", "")
        epoch = stats.get("epoch", -1)
        step = max(1, (stats.get("epochs", 10) or 10) // 10)
        if phase != self._phase:
            self._phase = phase
            if phase == "running":
                self._plain(f"ready: {stats.get('services')} services in "
                            f"{stats.get('elapsed_s', 0):.1f} s")
        if phase != "running" and not final:
            return
        due = epoch - self._last_epoch_printed >= step or now - self._last_plain >= 5.0
        if (due and epoch >= 0) or final:
            if final and epoch == self._last_epoch_printed:
                return
            self._last_epoch_printed = epoch
            self._last_plain = now
            self._plain(f"progress: epoch {epoch + 1}/{stats.get('epochs')}  "
                        + self._figures(stats))

    def end(self) -> None:
        if self._live is not None:
            self._live.stop()
            self._live = None

    # -- lines
    def _plain(self, text: str, stream: TextIO | None = None) -> None:
        with self._lock:
            s = stream or self.stream
            s.write(text + "\n")
            s.flush()

    def _print(self, markup: str, plain: str) -> None:
        if self._rich is not None:
            self._rich.print(markup)
        else:
            self._plain(plain)

    def warn(self, text: str) -> None:
        from rich.markup import escape

        self._print(f"[bold yellow]WARNING[/] {escape(text)}", f"WARNING: {text}")

    def note(self, text: str) -> None:
        from rich.markup import escape

        self._print(f"[dim]{escape(text)}[/]", text)

    def status(self, text: str) -> None:
        if self.show_progress:
            self.note(text + " ...")

    def error(self, text: str) -> None:
        from rich.markup import escape

        self._print(f"[bold red]{escape(text)}[/]", text)

    def service_line(self, text: str) -> None:
        """A service's log line (`-v`): printed above the live display."""
        if not self.verbose:
            return
        if self._rich is not None:
            from rich.text import Text

            self._rich.print(Text(text), soft_wrap=True)
        else:
            self._plain(text)

    # -- the end
    def summary(self, summary: dict, record: dict | None = None) -> None:
        rows = summary_rows(summary, record)
        if self.out.isatty():
            from rich.console import Console as RichConsole
            from rich.table import Table

            con = RichConsole(file=self.out, highlight=False)
            table = Table(show_header=False, box=None, padding=(0, 2), expand=False)
            table.add_column(style="bold", no_wrap=True)
            table.add_column(overflow="fold")
            for label, value in rows:
                style = None
                if label == "status":
                    style = "green" if value == "completed" else "yellow"
                table.add_row(label, value, style=style)
            con.print(table, width=con.width)
        else:
            self._plain(plain_summary(summary, record), self.out)

    def footer(self, run_dir: Path, summary: dict, record: dict | None = None) -> None:
        for line in footer_lines(run_dir, summary, record):
            self._plain(line, self.out)
