"""`deploy/`: every command line in it is one the CLI accepts, and the Kubernetes flow — router,
agents with `--id auto`, a trigger with `dorl swarm run` — works with real processes."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from dorl_runtime.cli.main import build_parser
from dorl_runtime.swarm.children import Children, dorl_command
from dorl_runtime.swarm.processes import free_port
from dorl_runtime.swarm.synthetic import write_synthetic_dataset

pytestmark = pytest.mark.timeout(120)
DEPLOY = Path(__file__).resolve().parent.parent / "deploy"


def _dockerfile_commands() -> list[list[str]]:
    text = (DEPLOY / "Dockerfile").read_text()
    entry = json.loads(re.search(r"^ENTRYPOINT (.+)$", text, re.M).group(1))
    cmd = json.loads(re.search(r"^CMD (.+)$", text, re.M).group(1))
    assert entry == ["dorl"], "the image's entry point is the dorl command"
    return [cmd]


LEAN_AGENT = ["python", "-m", "dorl_runtime.agent"]


def _yaml_commands(obj) -> list[list[str]]:
    """The full command line of every Kubernetes container (command + args) and Compose service
    (entrypoint + command), with the image's entry point `dorl` where none is given."""
    out = []
    if isinstance(obj, dict):
        if "image" in obj and ("args" in obj or "command" in obj):
            if "args" in obj:  # Kubernetes: command replaces the entry point
                out.append(list(obj.get("command") or ["dorl"]) + list(obj["args"]))
            else:  # Compose: entrypoint replaces it, command is the arguments
                out.append(list(obj.get("entrypoint") or ["dorl"]) + list(obj["command"]))
        for value in obj.values():
            out += _yaml_commands(value)
    elif isinstance(obj, list):
        for v in obj:
            out += _yaml_commands(v)
    return out


def _dorl_argv(argv: list[str]) -> list[str]:
    """`dorl ARGS` → ARGS; the lean agent entry point → `agent ARGS` (same options)."""
    if argv[:3] == LEAN_AGENT:
        return ["agent", *argv[3:]]
    assert argv[:1] == ["dorl"], f"{argv[:3]} is neither dorl nor the lean agent entry point"
    return argv[1:]


def deploy_commands() -> list[tuple[str, list[str]]]:
    cmds = [("Dockerfile", ["dorl", *c]) for c in _dockerfile_commands()]
    for path in sorted(DEPLOY.rglob("*.yaml")):
        for doc in yaml.safe_load_all(path.read_text()):
            cmds += [(path.name, c) for c in _yaml_commands(doc)]
    return cmds


def test_deploy_has_the_expected_roles():
    roles = {_dorl_argv(c)[0] for _, c in deploy_commands()}
    assert {"router", "agent", "swarm"} <= roles


@pytest.mark.parametrize("where, argv", deploy_commands(), ids=lambda v: v if isinstance(v, str) else " ".join(v[:4]))
def test_every_deploy_command_line_is_accepted(where, argv):
    from dorl_runtime.agent.command_line import standalone_parser

    parser = standalone_parser() if argv[:3] == LEAN_AGENT else build_parser()
    try:
        args = parser.parse_args(_dorl_argv(argv))
    except SystemExit as err:
        pytest.fail(f"{where}: `{' '.join(argv)}` is refused by the CLI (exit {err.code})")
    assert callable(args.func)


def test_kubernetes_flow_with_real_processes(tmp_path):
    # GIVEN the router and agent command lines of deploy/k8s, pointed at this machine
    ds = write_synthetic_dataset(tmp_path / "ds", agents=4, plans=6, dim=32)
    port = free_port()
    cmds = {_dorl_argv(c)[0]: c for name, c in deploy_commands() if name != "compose.yaml"}
    swap = {"tcp/0.0.0.0:7447": f"tcp/127.0.0.1:{port}", "tcp/dorl-router:7447": f"tcp/127.0.0.1:{port}",
            "tcp/router:7447": f"tcp/127.0.0.1:{port}", "/data": str(ds), "-1": "0"}
    env = {**os.environ, "DORL_ZENOH_USER": "dorl", "DORL_ZENOH_PASSWORD": "k8s-secret"}
    env.pop("DORL_AGENT_ID", None)
    with Children() as kids:
        router = kids.spawn("router", dorl_command(*[swap.get(a, a) for a in cmds["router"][1:]]),
                            env=env, stdout=subprocess.PIPE)
        assert router.proc.stdout.readline().startswith(b"dorl-router ready")
        for i in range(4):
            # a StatefulSet pod's host name ends in its ordinal: that is the agent's id
            argv = [sys.executable, "-m", "dorl_runtime.agent", *cmds["agent"][len(LEAN_AGENT):]]
            kids.spawn(f"agent-{i}", [swap.get(a, a) for a in argv], env={**env, "HOSTNAME": f"dorl-agent-{i}"})
        # WHEN the trigger job's command runs against them
        trigger = [c for _, c in deploy_commands() if c[1:3] == ["swarm", "run"]][0]
        argv = [swap.get(a, a) for a in trigger[1:]]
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


def test_two_routers_one_swarm(tmp_path):
    # GIVEN two routers joined to each other (two "sites") and agents split between them
    ds = write_synthetic_dataset(tmp_path / "ds", agents=4, plans=6, dim=32)
    pa, pb = free_port(), free_port()
    env = {**os.environ, "DORL_ZENOH_USER": "dorl", "DORL_ZENOH_PASSWORD": "two-sites"}
    with Children() as kids:
        ra = kids.spawn("ra", dorl_command("router", "--listen", f"tcp/127.0.0.1:{pa}"), env=env, stdout=subprocess.PIPE)
        assert ra.proc.stdout.readline().startswith(b"dorl-router ready")
        rb = kids.spawn("rb", dorl_command("router", "--listen", f"tcp/127.0.0.1:{pb}", "--connect", f"tcp/127.0.0.1:{pa}"),
                        env=env, stdout=subprocess.PIPE)
        assert rb.proc.stdout.readline().startswith(b"dorl-router ready")
        for i in range(4):
            port = pa if i % 2 else pb
            kids.spawn(f"agent-{i}", [sys.executable, "-m", "dorl_runtime.agent", "--id", str(i), "--swarm", "two",
                                      "--connect", f"tcp/127.0.0.1:{port}", "--dataset", str(ds)], env=env)
        # WHEN runs are triggered through one of the routers
        res = subprocess.run(dorl_command("swarm", "run", "--connect", f"tcp/127.0.0.1:{pa}", "--swarm", "two",
                                          "--agents", "4", "--iterations", "5", "--json", "--ready-timeout", "60"),
                             env=env, capture_output=True, text=True, timeout=100)
    # THEN the tree spans both sites
    assert res.returncode == 0, res.stderr[-2000:]
    run = json.loads(res.stdout)["runs"][0]
    assert run["completed"] and run["survivors"] == [0, 1, 2, 3] and run["messages"] == 2 * 3 * 5
