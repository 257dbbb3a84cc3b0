"""Starting: spawn the processes (the router first, the rest at once: each service waits
for its own peers before it goes ready) and wait until every service's liveliness token
is up, within the run's start-up deadline."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from typing import IO

from .. import transport
from ..services import topology
from .base import Child, Proc, Progress, exit_reason, port_listening, signal_name
from .report import Reporter
from .zygote import Zygote


class Starter(Reporter):
    def command(self, name: str) -> list[str]:
        c = self.children[name]
        return [*topology.module_command(c.spec, sys.executable), *c.argv]

    def child_env(self) -> dict[str, str]:
        """What every child runs with besides the runner's environment (BLAS threads off:
        the matrices are tiny, the cores shared; and a zygote must not fork threads)."""
        env = {"TOATRACK_LOG": self.log_level, "PYTHONUNBUFFERED": "1",
               transport.PARENT_PID_ENV: str(os.getpid())}
        if "OPENBLAS_NUM_THREADS" not in os.environ:
            env["OPENBLAS_NUM_THREADS"] = "1"
        return env

    def _start_zygote(self) -> None:
        """The pre-forked interpreter (start mode "zygote"); without one (it failed to
        start) every service is started as in the parallel mode."""
        try:
            self.zygote = Zygote(self.child_env(), log=lambda line: self.say("zygote", line),
                                 scenario=(self.scenario_arg, self.overrides))
            self.zygote.start()
        except OSError as exc:
            self.say("launch", f"no zygote ({exc}): starting every process directly")
            self.zygote = None

    def spawn(self, name: str, extra: list[str]) -> tuple[Proc, IO[bytes]]:
        """A new process for child `name`: (its handle, its output: stdout and stderr).
        Forked by the zygote when there is one (the router is not: it starts while the
        zygote imports), else a new interpreter."""
        z = self.zygote
        if z is not None and z.alive() and not self.children[name].spec.relays:
            try:
                return z.spawn(self.command(name) + extra, self.child_env())
            except OSError as exc:
                self.say("launch", f"zygote: {exc}: starting {name} directly")
        # no preexec_fn: this process has threads (pumps, Zenoh), so nothing may run between
        # fork and exec; the child sets PR_SET_PDEATHSIG itself and checks its parent is us
        proc = subprocess.Popen(self.command(name) + extra, stdin=subprocess.DEVNULL,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                env=dict(os.environ, **self.child_env()),
                                start_new_session=True)
        assert proc.stdout is not None
        return proc, proc.stdout

    def start_child(self, name: str, extra: list[str] | None = None) -> Proc:
        c = self.children[name]
        proc, output = self.spawn(name, list(extra or []))
        c.proc = proc
        c.expected_exit = False
        c.started_at = time.time()
        c.start_cpu_s = None
        c.history.append(proc.pid)
        c.pump = threading.Thread(target=self._pump, args=(c, output), daemon=True,
                                  name=f"pump-{name}")
        c.pump.start()
        return proc

    def _pump(self, child: Child, stream: IO[bytes]) -> None:
        with stream:
            for raw in iter(stream.readline, b""):
                line = raw.decode(errors="replace").rstrip()
                child.tail.append(line)
                self.say(child.name, line)

    def restart(self, name: str, extra: list[str] | None = None) -> Proc:
        c = self.children[name]
        if c.proc is not None and c.proc.poll() is None:
            self._terminate([c])
        elif c.proc is not None:
            c.handled = c.proc.pid  # a death the caller handles itself
        c.restarts += 1
        return self.start_child(name, extra)

    def wait_ready(self, names: list[str], timeout: float | None = None,
                   progress: Progress | None = None) -> bool:
        """Until every service hosted by `names` has its token up; False (with `failure`)
        when one exits first, the timeout (default the run's start-up deadline) passes or
        a stop was requested."""
        timeout = self.start_timeout if timeout is None else timeout
        want = {h for n in names for h in self.children[n].healths}
        deadline = time.time() + timeout
        next_query = 0.0
        while not self.stop.is_set() and time.time() < deadline:
            if want <= self._alive:
                return True
            if time.time() >= next_query:  # the subscriber's history may trail: ask
                self._alive |= self.tokens()
                if want <= self._alive:
                    return True
                next_query = time.time() + 1.0
            dead = [n for n in names if not self.alive(n)]
            if dead:
                c = self.children[dead[0]]
                assert c.proc is not None and c.proc.returncode is not None
                why = f"{c.name} exited before it was ready ({exit_reason(c.proc.returncode)})"
                last = c.last_line()
                self.failure = why + (f": {last}" if last else "")
                self.say("launch", self.failure)
                return False
            self._report(progress)
            self.stop.wait(0.05)
        if not self.stop.is_set():
            missing = sorted(want - self._alive)
            self.failure = (f"not ready within {timeout:g} s (--start-timeout): "
                            f"{', '.join(missing[:6])}" + (" ..." if len(missing) > 6 else ""))
        return False

    def start(self, ready_timeout: float | None = None,
              progress: Progress | None = None) -> bool:
        """Spawn every process and wait until every service's liveliness token is up.
        False (with `failure`) when one exits first, the deadline passes (default the
        run's start-up deadline) or a stop was requested."""
        self.t_start = time.time()
        self.phase = "starting"
        timeout = self.start_timeout if ready_timeout is None else ready_timeout
        self.say("launch", f"run {self.run_id}: {len(self.children)} processes, router "
                           f"{self.router}, {self.epochs} epochs at {self.speed:g}x "
                           f"({self.start_mode} start, deadline {timeout:g} s)")
        if self.start_mode == "zygote":
            self._start_zygote()
        starter = self._start_staged if self.start_mode == "staged" else self._start_parallel
        ok = not self.stop.is_set() and starter(timeout, progress)
        if ok:
            self.t_ready = time.time()
            self.phase = "running"
            self.say("launch", f"every service ready in {self.t_ready - self.t_start:.2f} s")
        elif self.stop.is_set():
            k, n = self.ready_count()
            self.failure = (f"stopped by {signal_name(self.stop_signal or 15)} during start-up "
                            f"({k} of {n} services ready)")
        return ok

    def start_order(self) -> list[str]:
        """The router first, then fusion and the recorder (the longest imports and
        warm-ups), the rest, the clock last."""
        def key(n: str) -> tuple[bool, bool, bool]:
            s = self.children[n].spec
            return (not s.relays, s.clock, s.service not in ("fusion", "recorder"))

        return sorted(self.children, key=key)

    def _start_parallel(self, timeout: float, progress: Progress | None) -> bool:
        # Everyone links to the router, so it goes first and has the CPU to itself (on two
        # cores, twenty importing processes would starve it) beside fusion; the rest start
        # once the router listens (its port polled, no fixed wait), the clock last.
        order = self.start_order()
        early = [n for n in order if self.children[n].spec.relays
                 or self.children[n].spec.service == "fusion"]
        for n in early:
            self.start_child(n)
        routers = [n for n in early if self.children[n].spec.relays]
        end = time.time() + timeout
        while routers and not self.stop.is_set() and time.time() < end:
            if port_listening(self.port):
                break
            if not self.alive(routers[0]):
                return self.wait_ready(routers, 0.1)  # says why it exited
            self.stop.wait(0.02)
            self._report(progress)
        for n in order:
            if self.stop.is_set():
                return False
            if n not in early:
                self.start_child(n)
        if not self._open_or_fail():
            return False
        return self.wait_ready(list(self.children), timeout, progress)

    def _open_or_fail(self) -> bool:
        try:
            self.open_session()  # a client's open waits for the router to listen
        except Exception as exc:
            self.failure = f"the runner's session did not open: {exc}"
            return False
        return True

    def _start_staged(self, timeout: float, progress: Progress | None) -> bool:
        """The former start: stage by stage, each once the previous one's tokens are up
        (kept to measure what the parallel start gains: benchmarks/reliability.py)."""
        for i, stage in enumerate(sorted({c.spec.stage for c in self.children.values()})):
            names = [n for n, c in self.children.items() if c.spec.stage == stage]
            for n in names:
                self.start_child(n)
            if i == 0 and not self._open_or_fail():
                return False
            if not self.wait_ready(names, timeout, progress):
                return False
        return True
