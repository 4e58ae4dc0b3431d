"""`deploy/`: every command line in it is one the CLI accepts, the flying and training swarms'
manifests agree with one another and with the image, and the Kubernetes flows work with real
processes — the EPOS swarm (router, agents with `--id auto`, `dorl swarm run`), the flying swarm
(router, world, drones with `--id auto`, a remote `dorl swarm fly` whose metrics are `dorl
evaluate`'s) and the training swarm (the learner too, drones with `--train`)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import yaml

from dorl_runtime.agent.flight import run_number
from dorl_runtime.cli.main import build_parser
from dorl_runtime.methods.evaluation import shipped_checkpoint
from dorl_runtime.swarm.children import Children, dorl_command
from dorl_runtime.swarm.fly_remote import WIRE_NOTE, episode_of_run, first_episode
from dorl_runtime.swarm.processes import free_port
from dorl_runtime.swarm.synthetic import write_synthetic_dataset

pytestmark = pytest.mark.timeout(120)
ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
LEAN_AGENT = ["python", "-m", "dorl_runtime.agent"]
# deploy/'s swarms by file: flying (the shipped policy), training (with the learner), and the
# EPOS-dataset swarm (everything else); Kubernetes' router and secret serve all three
FLAVOURS = {"compose.fly.yaml": "fly", "k8s/fly/": "fly", "k8s/train/": "train"}


def _dockerfile_commands() -> list[list[str]]:
    text = (DEPLOY / "Dockerfile").read_text()
    entry = json.loads(re.search(r"^ENTRYPOINT (.+)$", text, re.M).group(1))
    cmd = json.loads(re.search(r"^CMD (.+)$", text, re.M).group(1))
    assert entry == ["dorl"], "the image's entry point is the dorl command"
    return [cmd]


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
    """(file relative to deploy/, full command line) of every container deploy/ describes."""
    cmds = [("Dockerfile", ["dorl", *c]) for c in _dockerfile_commands()]
    for path in sorted(DEPLOY.rglob("*.yaml")):
        for doc in yaml.safe_load_all(path.read_text()):
            cmds += [(str(path.relative_to(DEPLOY)), c) for c in _yaml_commands(doc)]
    return cmds


def _flavour(where: str) -> str:
    return next((f for prefix, f in FLAVOURS.items() if where.startswith(prefix)), "epos")


def _role(argv: list[str]) -> str:
    """router, agent (EPOS), drone (flying agent), world, run (trigger), fly (trigger)."""
    args = _dorl_argv(argv)
    if args[0] == "agent":
        return "drone" if "--method" in args else "agent"
    return args[1] if args[0] == "swarm" else args[0]


def _option(argv: list[str], name: str) -> str | None:
    return argv[argv.index(name) + 1] if name in argv else None


@pytest.mark.starts_no_swarm
def test_deploy_has_the_expected_roles():
    roles = {f: {_role(c) for w, c in deploy_commands() if _flavour(w) == f} for f in ("epos", "fly", "train")}
    assert {"router", "agent", "run"} <= roles["epos"], "the EPOS-dataset swarm: router, agents, a `swarm run` trigger"
    assert {"world", "drone", "fly"} <= roles["fly"], "the flying swarm: the world, drones, a `swarm fly --connect` trigger"
    assert {"learner", "world", "drone", "fly"} <= roles["train"], "the training swarm: the learner too"


@pytest.mark.starts_no_swarm
@pytest.mark.parametrize("where, argv", deploy_commands(), ids=lambda v: v if isinstance(v, str) else " ".join(v[:4]))
def test_every_deploy_command_line_is_accepted(where, argv):
    from dorl_runtime.agent.command_line import standalone_parser

    parser = standalone_parser() if argv[:3] == LEAN_AGENT else build_parser()
    try:
        args = parser.parse_args(_dorl_argv(argv))
    except SystemExit as err:
        pytest.fail(f"{where}: `{' '.join(argv)}` is refused by the CLI (exit {err.code})")
    assert callable(args.func)


@pytest.mark.starts_no_swarm
def test_the_drones_fly_the_policy_the_image_ships():
    # the Dockerfile checks one path at build time; every drone must name exactly that one
    checked = re.findall(r"^RUN test -f (\S+)$", (DEPLOY / "Dockerfile").read_text(), re.M)
    assert len(checked) == 1, "the Dockerfile checks the shipped policy's installed path once"
    drones = [(w, c) for w, c in deploy_commands() if _role(c) == "drone"]
    policies = {_option(c, "--policy") for w, c in drones if _flavour(w) == "fly"}
    assert policies == {checked[0]}, f"drones fly {policies}, the image checks {checked[0]}"
    for w, c in drones:
        if _flavour(w) == "train":
            assert "--train" in c and "--policy" not in c, f"{w}: a learning drone flies the learner's weights"
    # the path is the package's own file, installed as package data
    assert checked[0].endswith("site-packages/dorl_runtime/methods/checkpoints/do-rl.npz")
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    assert "checkpoints/*" in data["dorl_runtime.methods"], "the shipped policies must be package data"
    assert shipped_checkpoint("do-rl").is_file()


@pytest.mark.starts_no_swarm
@pytest.mark.parametrize("flavour", ["compose.fly.yaml", "k8s/fly/", "k8s/train/"])
def test_a_flying_swarm_agrees_on_its_swarm_and_drones(flavour):
    cmds = [c for w, c in deploy_commands() if w.startswith(flavour) and _role(c) != "router"]
    by_role = {_role(c): c for c in cmds}
    swarms = {_option(c, "--swarm") for c in cmds}
    assert len(swarms) == 1, f"{flavour}: the world, drones and trigger name one swarm, not {swarms}"
    drones = {f"drones={_option(by_role['fly'], '--agents')}"}
    for role in {"world", "drone", "learner"} & set(by_role):
        sets = [a for a in by_role[role] if a.startswith("drones=")]
        assert set(sets) == drones, f"{flavour}: the {role} flies {sets}, the trigger waits for {drones}"
    docs = [d for p in sorted(DEPLOY.glob(flavour + ("*.yaml" if flavour.endswith("/") else "")))
            for d in yaml.safe_load_all(p.read_text()) if d]
    replicas = [d["spec"]["replicas"] for d in docs if d.get("kind") == "StatefulSet"]
    replicas += [s["deploy"]["replicas"] for d in docs for n, s in d.get("services", {}).items() if n == "drone"]
    assert replicas and {f"drones={r}" for r in replicas} == drones, f"{flavour}: {replicas} drone replicas"


@pytest.mark.starts_no_swarm
def test_episode_numbers_of_a_remote_fly():
    now = 1_760_000_000_000  # a Unix time in milliseconds
    for e, t, phase in [(0, 0, 0), (3, 7, 1), (now, 9_999, 1)]:
        assert episode_of_run(run_number(e, t, phase)) == e
    assert episode_of_run(-1) == -1
    assert first_episode(None, {}, now) == now, "from the wall clock"
    assert first_episode(12, {0: (-1, 0)}, now) == 12, "a given number, above every drone's"
    behind = {0: (run_number(now + 5, 1, 1), 0), 1: (run_number(now + 2, 0, 0), 3)}
    assert first_episode(None, behind, now) == now + 6, "above the last episode a drone flew"


@pytest.mark.starts_no_swarm
def test_remote_fly_refuses_local_options_before_connecting():
    base = ["swarm", "fly", "--connect", "tcp/127.0.0.1:1", "--swarm", "s"]
    for extra, says in [(["--policy", "x.npz"], "--policy"), (["--testbed", "sparse"], "--testbed"),
                        (["--netns"], "--netns"), (["--tls-ca", "ca.pem"], "user/password only")]:
        res = subprocess.run(dorl_command(*base, *extra), capture_output=True, text=True, timeout=60)
        assert res.returncode == 2 and says in res.stderr, res.stderr
    res = subprocess.run(dorl_command("swarm", "fly", "--swarm", "s"), capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "needs both --connect" in res.stderr


def _swap(argv: list[str], swap: dict[str, str]) -> list[str]:
    return [swap.get(a, a) for a in argv]


def _k8s(role: str, flavour: str) -> list[str]:
    """The one Kubernetes command line of `role` in a flavour (the router is shared by all)."""
    found = [c for w, c in deploy_commands() if w.startswith("k8s/") and _role(c) == role
             and (role == "router" or _flavour(w) == flavour)]
    assert len(found) == 1, f"{role}: {len(found)} command lines in deploy/k8s"
    return found[0]


def _start_router(kids: Children, port: int, env: dict) -> None:
    argv = _swap(_k8s("router", "epos")[1:], {"tcp/0.0.0.0:7447": f"tcp/127.0.0.1:{port}"})
    router = kids.spawn("router", dorl_command(*argv), env=env, stdout=subprocess.PIPE)
    assert router.proc.stdout.readline().startswith(b"dorl-router ready")


def _auth_env(password: str) -> dict:
    env = {**os.environ, "DORL_ZENOH_USER": "dorl", "DORL_ZENOH_PASSWORD": password}
    env.pop("DORL_AGENT_ID", None)
    return env


def test_kubernetes_flow_with_real_processes(tmp_path):
    # GIVEN the router and agent command lines of deploy/k8s, pointed at this machine
    ds = write_synthetic_dataset(tmp_path / "ds", agents=4, plans=6, dim=32)
    port = free_port()
    swap = {"tcp/dorl-router:7447": f"tcp/127.0.0.1:{port}", "/data": str(ds)}
    env = _auth_env("k8s-secret")
    with Children() as kids:
        _start_router(kids, port, env)
        for i in range(4):
            # a StatefulSet pod's host name ends in its ordinal: that is the agent's id
            argv = [sys.executable, "-m", "dorl_runtime.agent", *_k8s("agent", "epos")[len(LEAN_AGENT):]]
            kids.spawn(f"agent-{i}", _swap(argv, swap), env={**env, "HOSTNAME": f"dorl-agent-{i}"})
        # WHEN the trigger job's command runs against them
        argv = _swap(_k8s("run", "epos")[1:], swap)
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


def _evaluate(method: str, drones: int, periods: int, seeds: int) -> dict:
    res = subprocess.run(dorl_command("evaluate", "--method", method, "--drones", str(drones), "--periods",
                                      str(periods), "--seeds", str(seeds), "--json"),
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(res.stdout)


@pytest.mark.timeout(300)
def test_kubernetes_fly_flow_with_real_processes():
    # GIVEN the router, world and drone command lines of deploy/k8s, pointed at this machine, for
    # 4 drones and 2 periods, the policy being this checkout's shipped one
    port = free_port()
    policy = _option(_k8s("drone", "fly"), "--policy")
    swap = {"tcp/dorl-router:7447": f"tcp/127.0.0.1:{port}", policy: str(shipped_checkpoint("do-rl")),
            "drones=16": "drones=4"}
    small = ["--set", "periods=2"]
    env = _auth_env("fly-secret")
    want = _evaluate("do-rl", 4, 2, 1)
    with Children() as kids:
        _start_router(kids, port, env)
        kids.spawn("world", dorl_command(*_swap(_k8s("world", "fly")[1:], swap), *small), env=env)
        for i in range(4):
            argv = [sys.executable, "-m", "dorl_runtime.agent", *_k8s("drone", "fly")[len(LEAN_AGENT):]]
            kids.spawn(f"drone-{i}", [*_swap(argv, swap), *small], env={**env, "HOSTNAME": f"dorl-drone-{i}"})
        # WHEN the fly job's command runs against them, twice (a job run again)
        trigger = _swap(_k8s("fly", "fly")[1:], swap)
        trigger[trigger.index("--agents") + 1] = "4"
        trigger[trigger.index("--seeds") + 1] = "1"
        trigger[trigger.index("--ready-timeout") + 1] = "90"

        def fly(*extra: str) -> subprocess.CompletedProcess:
            return subprocess.run(dorl_command(*trigger, "--periods", "2", *extra), env=env,
                                  capture_output=True, text=True, timeout=200)

        runs = [fly(), fly()]
        # and once more by a trigger that expects another scenario than the world flies
        wrong = fly("--periods", "3")
    # THEN both fly the episode of `dorl evaluate`, numbered above the one before
    reports = []
    for res in runs:
        assert res.returncode == 0, res.stderr[-3000:]
        reports.append(json.loads(res.stdout))
    for got in reports:
        assert got["metrics"] == want["metrics"], "drones in pods fly the in-process episode exactly"
        assert got["drones"] == 4 and got["seeds"] == 1 and got["timeouts"] == {}
        comm = got["communication"]
        assert comm["by_kind"]["epos"]["messages"] > comm["by_kind"]["observation"]["messages"] > 0
        assert "wire_bytes" not in comm and comm["wire_bytes_note"] == WIRE_NOTE
        assert not any(got["episodes"][0]["missing"].values())
    assert reports[1]["remote"]["first_episode"] > reports[0]["remote"]["first_episode"]
    assert wrong.returncode == 2 and "the world flies 2 periods, this trigger expects 3" in wrong.stderr


@pytest.mark.timeout(300)
def test_kubernetes_train_flow_with_real_processes(tmp_path):
    # GIVEN the router, learner, world and learning-drone command lines of deploy/k8s, pointed at
    # this machine, for 2 drones, 2 periods and 2 episodes in one update
    port = free_port()
    out = tmp_path / "run"
    swap = {"tcp/dorl-router:7447": f"tcp/127.0.0.1:{port}", "drones=16": "drones=2", "5000": "2",
            "/runs/do-rl-swarm": str(out)}
    small = ["--set", "periods=2"]
    env = _auth_env("train-secret")
    with Children() as kids:
        _start_router(kids, port, env)
        learner = kids.spawn("learner", dorl_command(*_swap(_k8s("learner", "train")[1:], swap), *small,
                                                     "--set", "learner.envs=2", "--no-tensorboard"), env=env)
        kids.spawn("world", dorl_command(*_swap(_k8s("world", "train")[1:], swap), *small), env=env)
        for i in range(2):
            argv = [sys.executable, "-m", "dorl_runtime.agent", *_k8s("drone", "train")[len(LEAN_AGENT):]]
            kids.spawn(f"drone-{i}", [*_swap(argv, swap), *small], env={**env, "HOSTNAME": f"dorl-drone-train-{i}"})
        # WHEN the training job's command runs against them
        trigger = _swap(_k8s("fly", "train")[1:], swap)
        trigger[trigger.index("--agents") + 1] = "2"
        trigger[trigger.index("--ready-timeout") + 1] = "120"
        res = subprocess.run(dorl_command(*trigger, "--periods", "2"), env=env, capture_output=True, text=True,
                             timeout=250)
        learner_alive = learner.alive()
    # THEN both episodes are flown, every period's transition went to the learner and its weights
    # came back to the drones
    assert res.returncode == 0, res.stderr[-3000:]
    got = json.loads(res.stdout)
    assert got["seeds"] == 2 and got["timeouts"] == {}
    comm = got["communication"]["by_kind"]
    assert comm["transitions"]["messages"] == 2 * 2 * 2, "one transition per drone and period"
    assert comm["weights"]["messages"] >= 2, "every drone fetched the learner's weights"
    assert learner_alive and (out / "run.json").is_file()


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
