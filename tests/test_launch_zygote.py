"""A service forked by the zygote starts and ends as a new interpreter would: the same signal
dispositions (SIGPIPE ignored: a write to the pipe of a SIGKILLed runner raises EPIPE
instead of killing the recorder before it closes its recording), and its atexit handlers
run at its end. Real processes: a subreaper forks a stand-in service through the
zygote's own double fork, without the zygote's preload."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

SIGNALS = ("SIGTERM", "SIGINT", "SIGCHLD", "SIGPIPE", "SIGXFSZ", "SIGHUP", "SIGALRM")

FAKE_MAIN = f"""
import atexit, json, os, signal, sys

def dispositions():
    return {{s: repr(signal.getsignal(getattr(signal, s))) for s in {SIGNALS!r}}}

def main(argv):
    seen = dispositions()
    def at_exit():
        with open(argv[0], "w") as f:
            json.dump({{"signals": seen, "atexit": True}}, f)
    atexit.register(at_exit)
    try:
        os.write(2, b"nobody reads this\\n")  # the runner is gone
    except BrokenPipeError:
        pass
    return 3

if __name__ == "__main__":
    print(json.dumps(dispositions()))
"""

FORKER = """
import os, sys
from toatrack.launch import zygote
assert zygote.set_child_subreaper()
zygote.SERVICE_MODULE = "fakesvc"
r, w = os.pipe()
os.close(r)  # nobody reads the service's output, as after a SIGKILLed runner
control = os.open(os.devnull, os.O_RDONLY)
pid = zygote._fork_service(["-m", "fakesvc", sys.argv[1]], {}, w, os.getpid(), control)
print(zygote.ForkedProc(pid).wait(timeout=30))
"""


def test_a_forked_service_starts_and_ends_as_a_new_interpreter(tmp_path):
    pkg = tmp_path / "fakesvc"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "__main__.py").write_text(textwrap.dedent(FAKE_MAIN))
    path = os.pathsep.join([str(tmp_path), *sys.path])
    env = {**os.environ, "PYTHONPATH": path}
    fresh = subprocess.run([sys.executable, "-m", "fakesvc"], env=env, capture_output=True,
                           text=True, timeout=60, check=True)
    marker = tmp_path / "ended.json"
    forked = subprocess.run([sys.executable, "-c", FORKER, str(marker)], env=env,
                            capture_output=True, text=True, timeout=60)
    assert forked.returncode == 0, forked.stderr
    assert forked.stdout.split()[-1] == "3", forked.stdout  # its own exit, not SIGPIPE (-13)
    ended = json.loads(marker.read_text())
    assert ended["atexit"]
    assert ended["signals"] == json.loads(fresh.stdout), (ended["signals"], fresh.stdout)
