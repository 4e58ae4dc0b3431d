"""`deploy/`: every command line in it is one the CLI accepts, and the Kubernetes flow — router,
agents with `--id auto`, a trigger with `dorl swarm run` — works with real processes."""

from __future__ import annotations

import json
import os
import re
import subprocess
from pathlib import Path

import pytest
import yaml

from dorl_runtime.cli.main import build_parser
from dorl_runtime.swarm.orchestrator import free_port
from dorl_runtime.swarm.procs import Children, dorl_command
from dorl_runtime.swarm.synthetic import write_dataset

pytestmark = pytest.mark.timeout(120)
DEPLOY = Path(__file__).resolve().parent.parent / "deploy"


def _dockerfile_commands() -> list[list[str]]:
    text = (DEPLOY / "Dockerfile").read_text()
    entry = json.loads(re.search(r"^ENTRYPOINT (.+)$", text, re.M).group(1))
    cmd = json.loads(re.search(r"^CMD (.+)$", text, re.M).group(1))
    assert entry == ["dorl"], "the image's entry point is the dorl command"
    return [cmd]


def _yaml_commands(obj) -> list[list[str]]:
    """Every `command:` of a Compose service and `args:` of a Kubernetes container."""
    out = []
    if isinstance(obj, dict):
        for key, value in obj.items():
            if key in ("command", "args") and isinstance(value, list) and all(isinstance(v, str) for v in value):
                out.append(value)
            else:
                out += _yaml_commands(value)
    elif isinstance(obj, list):
        for v in obj:
            out += _yaml_commands(v)
    return out


def deploy_commands() -> list[tuple[str, list[str]]]:
    cmds = [("Dockerfile", c) for c in _dockerfile_commands()]
    for path in sorted(DEPLOY.rglob("*.yaml")):
        for doc in yaml.safe_load_all(path.read_text()):
            cmds += [(path.name, c) for c in _yaml_commands(doc)]
    return cmds


def test_deploy_has_the_expected_roles():
    roles = {c[0] for _, c in deploy_commands()}
    assert {"router", "agent", "swarm"} <= roles


@pytest.mark.parametrize("where, argv", deploy_commands(), ids=lambda v: v if isinstance(v, str) else " ".join(v[:2]))
def test_every_deploy_command_line_is_accepted(where, argv):
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as err:
        pytest.fail(f"{where}: `dorl {' '.join(argv)}` is refused by the CLI (exit {err.code})")
    assert callable(args.func)


def test_kubernetes_flow_with_real_processes(tmp_path):
    # GIVEN the router and agent command lines of deploy/k8s, pointed at this machine
    ds = write_dataset(tmp_path / "ds", agents=4, plans=6, dim=32)
    port = free_port()
    cmds = {c[0]: c for _, c in deploy_commands() if c[0] in ("router", "agent")}
    swap = {"tcp/0.0.0.0:7447": f"tcp/127.0.0.1:{port}", "tcp/dorl-router:7447": f"tcp/127.0.0.1:{port}",
            "tcp/router:7447": f"tcp/127.0.0.1:{port}", "/data": str(ds), "-1": "0"}
    env = {**os.environ, "DORL_ZENOH_USER": "dorl", "DORL_ZENOH_PASSWORD": "k8s-secret"}
    env.pop("DORL_AGENT_ID", None)
    with Children() as kids:
        router = kids.spawn("router", dorl_command(*[swap.get(a, a) for a in cmds["router"]]),
                            env=env, stdout=subprocess.PIPE)
        assert router.proc.stdout.readline().startswith(b"dorl-router ready")
        for i in range(4):
            # a StatefulSet pod's host name ends in its ordinal: that is the agent's id
            kids.spawn(f"agent-{i}", dorl_command(*[swap.get(a, a) for a in cmds["agent"]]),
                       env={**env, "HOSTNAME": f"dorl-agent-{i}"})
        # WHEN the trigger job's command runs against them
        trigger = [c for _, c in deploy_commands() if c[:2] == ["swarm", "run"]][0]
        argv = [swap.get(a, a) for a in trigger]
        argv[argv.index("--agents") + 1] = "4"
        res = subprocess.run(dorl_command(*argv, "--iterations", "5", "--ready-timeout", "60"),
                             env=env, capture_output=True, text=True, timeout=100)
    # THEN every run completes over the four agents
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout)
    assert out["agents"] == 4
    for run in out["runs"]:
        assert run["completed"] and run["survivors"] == [0, 1, 2, 3]
        assert run["messages"] == 2 * 3 * 5
