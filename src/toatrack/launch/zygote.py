"""A pre-forked interpreter: one process does the imports every service shares (numpy,
msgspec, zenoh, the scenario and measurement models, the service mains), then forks each
service on request, so N processes pay for one import. One process per service stays the
shape of the run (each its own session, identity, pid and process group).

Fork safety: the zygote never opens a Zenoh session nor calls into Zenoh's runtime, so
no Zenoh thread exists when it forks (each child opens its own session after the fork);
the BLAS threads numpy would start are turned off (OPENBLAS_NUM_THREADS=1). Each service
is forked twice (zygote -> intermediate -> service, the intermediate exits at once) so that
it is re-parented to the runner, which sets PR_SET_CHILD_SUBREAPER: the runner then waits
for it, and its parent-death signal and parent check (transport.adopt_parent) work as for
a process the runner spawned itself.

Protocol (a Unix SOCK_SEQPACKET socketpair, one JSON message per request, the service's
output pipe passed as SCM_RIGHTS): {"argv": [...], "env": {...}} -> {"pid": N} or
{"error": "..."}."""

from __future__ import annotations

import atexit
import gc
import importlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from typing import IO, Any

from .. import transport

PR_SET_CHILD_SUBREAPER = 36
# what the zygote imports before it forks: everything a service main imports
PRELOAD = tuple(f"toatrack.services.{s}.__main__" for s in
                ("router", "target", "anchor", "mobile", "navigator", "fusion", "recorder"))
SERVICE_MODULE = "toatrack.services."
REPARENT_WAIT_S = 2.0  # a forked service waits this long at most to be the runner's child
# the dispositions a new interpreter starts with, so a forked service is as a spawned one:
# Python ignores SIGPIPE and SIGXFSZ, so that a write to a pipe nobody reads (the output
# pipe of a SIGKILLed runner) raises EPIPE instead of killing the process
FRESH_SIGNALS = ((signal.SIGTERM, signal.SIG_DFL), (signal.SIGCHLD, signal.SIG_DFL),
                 (signal.SIGINT, signal.default_int_handler),
                 (signal.SIGPIPE, signal.SIG_IGN), (signal.SIGXFSZ, signal.SIG_IGN))


def set_child_subreaper() -> bool:
    """Make this process the reaper of its orphaned descendants (Linux >= 3.4)."""
    if transport._LIBC is None:
        return False
    return transport._LIBC.prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) == 0


class ForkedProc:
    """A service forked by the zygote and re-parented to this process: what the runner
    needs of a subprocess.Popen (pid, poll, wait, returncode)."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.returncode: int | None = None
        self._lock = threading.Lock()

    def poll(self) -> int | None:
        with self._lock:
            if self.returncode is None:
                try:
                    pid, status = os.waitpid(self.pid, os.WNOHANG)
                except ChildProcessError:  # reaped elsewhere: its status is lost
                    self.returncode = -signal.SIGKILL
                    return self.returncode
                if pid == self.pid:
                    self.returncode = os.waitstatus_to_exitcode(status)
            return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        end = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if end is not None and time.monotonic() >= end:
                raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout or 0.0)
            time.sleep(0.01)
        assert self.returncode is not None
        return self.returncode


class Zygote:
    """The runner's handle on a zygote process (started with `start`)."""

    def __init__(self, env: dict[str, str], log: Any = None,
                 scenario: tuple[str, list[str]] | None = None) -> None:
        self.env = env
        self.scenario = scenario  # (scenario, overrides): loaded once before any fork
        self.proc: subprocess.Popen[bytes] | None = None
        self.sock: socket.socket | None = None
        self._lock = threading.Lock()
        self.log = log  # a callable(line) for the zygote's own output
        self.pump: threading.Thread | None = None

    def start(self) -> None:
        if not set_child_subreaper():
            raise OSError("PR_SET_CHILD_SUBREAPER is not available")
        mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        env = {**os.environ, **self.env, "PYTHONUNBUFFERED": "1"}
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        warm = json.dumps(list(self.scenario) if self.scenario else None)
        self.proc = subprocess.Popen(
            [sys.executable, "-P", "-c", "import sys; from toatrack.launch.zygote import serve; "
             f"sys.exit(serve({theirs.fileno()}, sys.argv[1]))", warm],
            pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, env=env, start_new_session=True)
        theirs.close()
        self.sock = mine
        self.pump = threading.Thread(target=self._pump, daemon=True, name="pump-zygote")
        self.pump.start()

    def _pump(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for raw in iter(self.proc.stdout.readline, b""):
            if self.log is not None:
                self.log(raw.decode(errors="replace").rstrip())

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def spawn(self, argv: list[str], env: dict[str, str]) -> tuple[ForkedProc, IO[bytes]]:
        """Fork one service (argv: `-m toatrack.services.<name>` and its flags); raises
        OSError when the zygote cannot."""
        r, w = os.pipe()
        try:
            with self._lock:
                if self.sock is None or not self.alive():
                    raise OSError("the zygote is not running")
                msg = json.dumps({"argv": argv, "env": env}).encode()
                socket.send_fds(self.sock, [msg], [w])
                reply = self.sock.recv(1 << 16)
        finally:
            os.close(w)
        out = json.loads(reply) if reply else {"error": "the zygote closed its socket"}
        if "pid" not in out:
            os.close(r)
            raise OSError(f"the zygote could not fork: {out.get('error')}")
        return ForkedProc(int(out["pid"])), open(r, "rb")  # noqa: SIM115

    def stop(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        if self.pump is not None:
            self.pump.join(timeout=1.0)


# --------------------------------------------------------------------------- the zygote


def _run_service(argv: list[str], env: dict[str, str], out_fd: int, parent: int,
                 control: int) -> None:
    """In the forked service: its own session and process group, its output on the pipe,
    a new interpreter's signal dispositions, the runner as its parent, then the service's
    main, and at its end the atexit handlers. Never returns."""
    code = 1
    try:
        os.close(control)  # the zygote's end: only the zygote may hold it
        os.setsid()
        os.dup2(out_fd, 1)
        os.dup2(out_fd, 2)
        os.close(out_fd)
        devnull = os.open(os.devnull, os.O_RDONLY)
        os.dup2(devnull, 0)
        os.close(devnull)
        for sig, disposition in FRESH_SIGNALS:
            signal.signal(sig, disposition)
        end = time.monotonic() + REPARENT_WAIT_S
        while os.getppid() != parent and time.monotonic() < end:
            time.sleep(0.001)
        os.environ.update(env)
        module = argv[argv.index("-m") + 1]
        if not module.startswith(SERVICE_MODULE):
            raise ValueError(f"not a service: {module}")
        main = importlib.import_module(f"{module}.__main__").main
        sys.argv = [module, *argv[argv.index("-m") + 2:]]
        code = int(main(sys.argv[1:]) or 0)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:
        import traceback

        traceback.print_exc()
    finally:
        atexit._run_exitfuncs()  # as an interpreter's exit does (Rerun's flush, logging's)
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except Exception:
                pass
        os._exit(code)


def _fork_service(argv: list[str], env: dict[str, str], out_fd: int, parent: int,
                  control: int) -> int:
    """Fork twice; returns the service's pid (a grandchild, now the runner's child)."""
    r, w = os.pipe()
    mid = os.fork()
    if mid == 0:  # the intermediate: fork the service, say its pid, exit at once
        os.close(r)
        pid = os.fork()
        if pid == 0:
            os.close(w)
            _run_service(argv, env, out_fd, parent, control)
        os.write(w, str(pid).encode())
        os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as f:
        text = f.read()
    os.waitpid(mid, 0)  # when it is reaped, its child has been re-parented to the runner
    return int(text)


def preload(warm: str) -> None:
    """Import what the services import, and load the run's scenario once (what that
    imports lazily: the estimator registry, scipy, Clarabel); then freeze the heap, so the
    children's garbage collections do not touch (and copy) the shared pages."""
    for name in PRELOAD:
        importlib.import_module(name)
    spec = json.loads(warm)
    if spec:
        from ..scenario import ScenarioError, load_scenario

        try:
            load_scenario(spec[0], spec[1])
        except ScenarioError:
            pass  # the runner refused it already; a service will say so itself
    gc.collect()
    gc.freeze()


def serve(fd: int, warm: str = "null") -> int:
    """The zygote's loop: preload, then fork a service per request until the socket closes."""
    transport.adopt_parent(signal.SIGKILL)  # dies with the runner
    parent = os.getppid()
    t0 = time.process_time()
    preload(warm)
    print(f"zygote ready: {len(sys.modules)} modules in {time.process_time() - t0:.2f} "
          f"CPU s (pid {os.getpid()})", flush=True)
    sock = socket.socket(fileno=fd)
    while True:
        try:
            msg, fds, _flags, _addr = socket.recv_fds(sock, 1 << 20, 1)
        except OSError:
            return 0
        if not msg:
            return 0  # the runner closed its end
        try:
            req = json.loads(msg)
            pid = _fork_service(list(req["argv"]), dict(req["env"]), fds[0], parent, fd)
            reply: dict[str, Any] = {"pid": pid}
        except Exception as exc:
            reply = {"error": repr(exc)}
        finally:
            for f in fds:
                os.close(f)
        sock.send(json.dumps(reply).encode())
