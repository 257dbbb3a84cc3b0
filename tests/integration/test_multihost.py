"""Two hosts, secure, by docs/secure.md's recipe alone (issue 15.8): two network namespaces
this test makes, joined by a veth pair with addresses only between them (10.200.0.1 and
10.200.0.2), nothing on the host's own network touched; skipped where namespaces cannot be
made (needs root, CAP_SYS_ADMIN and CAP_NET_ADMIN).

Host A runs the router, the recorder, fusion, the navigator and the target; host B the 15
anchors and the mobile. The material is made once (`python -m toatrack.security ...
--router-san 10.200.0.1`), and each host gets only ca.pem and its own nodes' files (no CA
key anywhere). The recorder is started without --epochs: it learns the run's length from
the target. Every process is stopped by its process group, also on failure."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from toatrack.recording import verify

pytestmark = pytest.mark.integration

RUN, EPOCHS, SPEED = "hosts", 40, 5.0
A, B = "10.200.0.1", "10.200.0.2"
HOST_A = ("router-0", "recorder-0", "fusion-0", "navigator-0", "target-0")


def _can_make_namespaces() -> bool:
    if os.geteuid() != 0 or not shutil.which("unshare") or not shutil.which("nsenter") \
            or not shutil.which("ip"):
        return False
    probe = subprocess.run(["unshare", "-n", "sh", "-c",
                            "ip link add t0 type veth peer name t1"], capture_output=True,
                           timeout=30)
    return probe.returncode == 0


class Namespaces:
    """Two network namespaces, each held by a `sleep` process, joined by a veth pair."""

    def __init__(self) -> None:
        self.holders = [subprocess.Popen(["unshare", "-n", "sleep", "3600"],
                                         start_new_session=True) for _ in range(2)]
        time.sleep(0.3)
        a, b = (h.pid for h in self.holders)
        self.ns = {A: f"/proc/{a}/ns/net", B: f"/proc/{b}/ns/net"}
        self.ip(A, "link", "add", "vha", "type", "veth", "peer", "name", "vhb", "netns",
                str(b))
        for addr, dev in ((A, "vha"), (B, "vhb")):
            self.ip(addr, "addr", "add", f"{addr}/24", "dev", dev)
            self.ip(addr, "link", "set", dev, "up")
            self.ip(addr, "link", "set", "lo", "up")

    def ip(self, host: str, *args: str) -> None:
        subprocess.run(["nsenter", f"--net={self.ns[host]}", "ip", *args], check=True,
                       capture_output=True, timeout=30)

    def spawn(self, host: str, args: list[str], log: Path) -> subprocess.Popen:
        return subprocess.Popen(["nsenter", f"--net={self.ns[host]}", sys.executable, "-P",
                                 "-m", *args], stdout=log.open("w"), stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})

    def close(self) -> None:
        for h in self.holders:
            h.kill()
            h.wait()


def stop(procs: list[subprocess.Popen], sig: int = signal.SIGTERM, wait: float = 20) -> None:
    for p in procs:
        if p.poll() is None:
            try:
                os.killpg(p.pid, sig)
            except ProcessLookupError:
                pass
    end = time.time() + wait
    for p in procs:
        try:
            p.wait(timeout=max(0.1, end - time.time()))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def host_dir(material: Path, dest: Path, names) -> Path:
    """What one host gets: ca.pem and its own nodes' certificates and keys."""
    dest.mkdir(mode=0o700)
    shutil.copy2(material / "ca.pem", dest / "ca.pem")
    for cn in names:
        for ext in (".pem", ".key"):
            shutil.copy2(material / f"{cn}{ext}", dest / f"{cn}{ext}")
    return dest


@pytest.mark.skipif(not _can_make_namespaces(), reason="no network namespaces here (root, "
                                                       "CAP_NET_ADMIN)")
def test_a_secure_run_across_two_hosts_by_the_recipe(tmp_path):
    port = 7447
    material = tmp_path / "secure"
    subprocess.run([sys.executable, "-m", "toatrack.security", str(material), "--scenario",
                    "example1", "--run-id", RUN, "--router-san", A, "--router-listen",
                    f"tls/{A}:{port}"], check=True, capture_output=True, timeout=120)
    assert not (material / "ca.key").exists()  # the CA key is apart (secure-ca/)
    anchors = [f"anchor-{i}" for i in range(15)]
    dir_a = host_dir(material, tmp_path / "host-a", HOST_A)
    dir_b = host_dir(material, tmp_path / "host-b", [*anchors, "mobile-0"])
    shutil.copy2(material / "policy.json5", dir_a / "policy.json5")  # the router enforces
    out = tmp_path / "runs"
    common = ["--scenario", "example1", "--run-id", RUN, "--speed", str(SPEED),
              "-e", f"tls/{A}:{port}", "--wait-timeout", "240"]
    ns = Namespaces()
    logs = tmp_path / "logs"
    logs.mkdir()
    procs: dict[str, subprocess.Popen] = {}
    try:
        procs["router"] = ns.spawn(A, ["toatrack.services.router", "--secure", str(dir_a),
                                       "-l", f"tls/{A}:{port}", "--run-id", RUN],
                                   logs / "router.log")
        time.sleep(1.0)
        for name, extra in (("recorder", ["--out", str(out)]), ("fusion", []),
                            ("navigator", [])):
            procs[name] = ns.spawn(A, [f"toatrack.services.{name}", *common, "--secure",
                                       str(dir_a), *extra], logs / f"{name}.log")
        procs["anchors"] = ns.spawn(B, ["toatrack.services.anchor", *common, "--secure",
                                        str(dir_b), "--ids", "0-14", "--jitter", "none"],
                                    logs / "anchors.log")
        procs["mobile"] = ns.spawn(B, ["toatrack.services.mobile", *common, "--secure",
                                       str(dir_b), "--id", "0"], logs / "mobile.log")
        procs["target"] = ns.spawn(A, ["toatrack.services.target", *common, "--secure",
                                       str(dir_a), "--epochs", str(EPOCHS)],
                                   logs / "target.log")
        rc = procs["target"].wait(timeout=420)
        assert rc == 0, (logs / "target.log").read_text()[-2000:]
        stop([procs[n] for n in ("mobile", "anchors", "navigator", "fusion")])
        stop([procs["recorder"]], wait=30)
        stop([procs["router"]])
    finally:
        stop(list(procs.values()), signal.SIGKILL, wait=5)
        ns.close()
    s = json.loads((out / RUN / "summary.json").read_text())
    rec = s["recording"]
    assert s["epochs"] == EPOCHS, s["epochs"]  # from the target: no --epochs given
    assert rec["complete"] and rec["stop"] == "end-of-run", rec
    assert s["epochs_estimated"] >= EPOCHS - 2, s["epochs_estimated"]
    assert s["messages"]["toa"]["received"] >= 0.95 * EPOCHS * 31
    assert s["target_rmse_m"] < 1.5, s["target_rmse_m"]
    verify(out / RUN)
    fusion = (logs / "fusion.log").read_text()
    assert "discovered anchor/14" in fusion, fusion[-2000:]
