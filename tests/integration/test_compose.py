"""compose.yaml is generated from the runner's process list and stays in step with it."""

from __future__ import annotations

import importlib
from pathlib import Path

import yaml

from toatrack.scenario import load_scenario
from toatrack.services import topology

ROOT = Path(__file__).resolve().parents[2]


def test_committed_compose_is_up_to_date():
    assert (ROOT / "compose.yaml").read_text() == topology.compose_yaml(), (
        "regenerate: python -m toatrack.services.topology > compose.yaml")


def test_compose_parses_and_every_command_is_one_the_runner_starts():
    doc = yaml.safe_load((ROOT / "compose.yaml").read_text())
    services = doc["services"]
    plan = topology.plan(load_scenario(topology.COMPOSE_SCENARIO))
    assert sorted(services) == sorted(p.name for p in plan)
    assert services["router"]["image"].startswith("eclipse/zenoh")
    images = {s.get("image") for n, s in services.items() if n != "router"}
    assert images == {topology.PROJECT_IMAGE}
    for p in plan:
        svc = services[p.name]
        assert svc.get("network_mode") == "host"
        cmd = svc["command"]
        if p.service == "router":
            assert "tcp/127.0.0.1:7447" in cmd
            continue
        assert cmd[:3] == ["python", "-m", f"toatrack.services.{p.service}"]
        argv = cmd[3:]
        # the runner's argv for this process, with compose's variables in place of values
        runner_argv = topology.service_argv(p, scenario="example1", run_id="${RUN_ID:-compose}",
                                            speed="${SPEED:-1}", router="tcp/127.0.0.1:7447")
        assert argv[:len(runner_argv) - len(p.args)] == runner_argv[:len(runner_argv)
                                                                    - len(p.args)]
        # and the service itself accepts it (variables filled in as compose would)
        filled = [a.replace("${RUN_ID:-compose}", "compose").replace("${SPEED:-1}", "1")
                  .replace("${ESTIMATOR:-wmma}", "wmma").replace("${EPOCHS:-100}", "100")
                  for a in argv]
        module = importlib.import_module(f"toatrack.services.{p.service}.__main__")
        args = module.build_parser().parse_args(filled)
        assert args.run_id == "compose" and args.connect == ["tcp/127.0.0.1:7447"]
        for endpoint in [*(args.connect or []), *(args.listen or [])]:
            assert "127.0.0.1" in endpoint


def test_dockerfile_exists_and_installs_the_project():
    text = (ROOT / "docker" / "Dockerfile").read_text()
    assert "pip install" in text and "toatrack" in text
