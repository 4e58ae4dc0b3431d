"""`dorl swarm up` as a user runs it: JSON output, bad input, and no orphan after Ctrl-C or a
SIGKILLed orchestrator."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from cli_helpers import dorl, processes_mentioning

from dorl_runtime.swarm.children import dorl_command
from dorl_runtime.swarm.synthetic import write_synthetic_dataset

pytestmark = pytest.mark.timeout(120)



def _wait_swarm_up(logs: Path, ds: Path, agents: int) -> None:
    """Until every agent has logged "agent up" and the router and agents run (their command lines
    name the dataset)."""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        ups = [p for p in logs.glob("agent-*.log") if b"agent up" in p.read_bytes()]
        if len(ups) == agents and len(processes_mentioning(str(ds))) >= agents + 1:
            return
        time.sleep(0.1)  # waiting on other processes' logs: no event to wait on
    pytest.fail("the swarm did not start")


def _kill_swarm(proc: subprocess.Popen, ds: Path) -> None:
    """Clean-up whatever a test left: the orchestrator's process group, then any agent or router."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    for pid in processes_mentioning(str(ds)):
        os.kill(pid, signal.SIGKILL)


def _wait_gone(marker: str, timeout: float = 15.0) -> list[int]:
    deadline = time.monotonic() + timeout
    left = processes_mentioning(marker)
    while left and time.monotonic() < deadline:
        time.sleep(0.1)  # polling the process table: there is no event for "someone else exited"
        left = processes_mentioning(marker)
    return left


def test_swarm_up_json(tmp_path):
    ds = write_synthetic_dataset(tmp_path / "ds", agents=4, plans=6, dim=32)
    res = subprocess.run(
        dorl_command("swarm", "up", "--dataset", str(ds), "--iterations", "6", "--runs", "2", "--json"),
        capture_output=True, text=True, timeout=90,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout)
    assert out["agents"] == 4 and len(out["runs"]) == 2
    for run in out["runs"]:
        assert run["completed"]
        assert len(run["global_cost"]) == 6 and len(run["selected"]) == 6
        assert run["messages"] == 2 * 3 * 6
        assert run["wire_bytes"]["total"] > 0 and run["wall_s"] > 0
        assert set(run["final"]) == {"0", "1", "2", "3"}
    assert processes_mentioning(str(ds)) == []


@pytest.mark.parametrize(
    "args, words",
    [
        (["--dataset", "/nonexistent"], "not a folder"),
        (["--runs", "0"], "--runs"),
        (["--agents", "99"], "the dataset has 2 agents"),
        (["--global-cost", "nope"], "global_cost"),
        (["--faults", "/nonexistent.toml"], "cannot read fault plan"),
    ],
)
@pytest.mark.starts_no_swarm
def test_swarm_up_refuses_bad_input(tmp_path, args, words):
    ds = write_synthetic_dataset(tmp_path / "ds", agents=2, plans=2, dim=8)
    argv = ["swarm", "up"] + (args if "--dataset" in args else ["--dataset", str(ds)] + args)
    res = subprocess.run(dorl_command(*argv), capture_output=True, text=True, timeout=30)
    assert res.returncode == 2, res.stderr
    assert words in res.stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_no_orphans_when_the_orchestrator_stops(tmp_path, sig):
    # GIVEN a swarm in the middle of a very long run
    ds = write_synthetic_dataset(tmp_path / "ds", agents=4, plans=6, dim=32)
    logs = tmp_path / "logs"
    logs.mkdir()
    proc = subprocess.Popen(
        dorl_command("swarm", "up", "--dataset", str(ds), "--iterations", "1000000", "--log-dir", str(logs)),
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True,
    )
    try:
        _wait_swarm_up(logs, ds, agents=4)
        # WHEN the orchestrator gets Ctrl-C, or is killed outright
        proc.send_signal(sig)
        proc.wait(timeout=30)
        # THEN no router or agent process is left behind
        assert _wait_gone(str(ds)) == []
        if sig == signal.SIGINT:
            assert proc.returncode == 130
    finally:
        _kill_swarm(proc, ds)


def test_swarm_up_with_a_fault_plan(tmp_path):
    ds = write_synthetic_dataset(tmp_path / "ds", agents=5, plans=8, dim=32, seed=1)
    plan = tmp_path / "plan.toml"
    plan.write_text('seed = 2\n[[fault]]\naction = "kill"\nat_iteration = 3\nrandom = 1\n')
    res = subprocess.run(
        dorl_command("swarm", "up", "--dataset", str(ds), "--iterations", "200", "--faults", str(plan), "--json"),
        capture_output=True, text=True, timeout=90,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    run = json.loads(res.stdout)["runs"][0]
    fault = run["faults"][0]
    assert run["completed"] and len(run["survivors"]) == 4
    assert fault["applied"] and fault["action"] == "kill" and len(fault["agents"]) == 1
    assert fault["agents"][0] not in run["survivors"]
    assert 0 <= fault["detect_s"] <= fault["resume_s"] <= fault["repair_s"] < 10
    assert run["fault_free_global_cost"] is not None and run["cost_vs_fault_free"] is not None


# Every case below used to start a router and agents and end 60-120 s later in "swarm did not
# form" or "run timed out" (or a traceback); each is now one line, exit 2, before any process starts.
def _bad_datasets(root: Path) -> dict[str, tuple[list[str], str]]:
    ds = write_synthetic_dataset(root / "ds", agents=2, plans=2, dim=8)

    def variant(name: str, files: dict[str, bytes]) -> str:
        d = write_synthetic_dataset(root / name, agents=2, plans=2, dim=8)
        for fname, data in files.items():
            (d / fname).write_bytes(data)
        return str(d)

    return {
        "malformed": (["--dataset", variant("malformed", {"agent_1.plans": b"1:1,1,1,1,1,1,1,1\ngarbage\n"})],
                      "agent_1.plans:2: expected 'cost:v0,v1,...'"),
        "binary": (["--dataset", variant("binary", {"agent_1.plans": b"1:1,1\n\x7fELF\x02\x01\xff\xfe\x00"})],
                   "agent_1.plans:2: not UTF-8 text"),
        "plans 0": (["--dataset", str(ds), "--plans", "0"], "--plans 0: must be >= 1"),
        "no --target": (["--dataset", variant("twotargets", {"other.target": b"1,1,1,1,1,1,1,1\n"})],
                        "several target files (goal.target, other.target); choose one with --target"),
        "missing --target": (["--dataset", str(ds), "--target", str(root / "nope.target")],
                             "nope.target: no such file"),
        "unequal plans": (["--dataset", variant("unequal", {"agent_1.plans": b"1:1,1,1\n"})],
                          "agent_1.plans: plans have 3 values, agent_0.plans has 8"),
        "short target": (["--dataset", variant("shorttarget", {"goal.target": b"1,2,3\n"})],
                         "goal.target: the target has 3 values, plans have 8"),
        "log dir": (["--dataset", str(ds), "--log-dir", str(root / "missing" / "logs")],
                    "--log-dir " + str(root / "missing" / "logs") + ": no such folder"),
        "seed": (["--dataset", str(ds), "--seed", str(2**64)], "--seed 18446744073709551616: must be in"),
        "lease 0": (["--dataset", str(ds), "--lease-ms", "0"], "--lease-ms 0: must be >= 100"),
        "run timeout 0": (["--dataset", str(ds), "--run-timeout", "0"], "--run-timeout 0.0: must be a positive"),
        "run timeout -5": (["--dataset", str(ds), "--run-timeout", "-5"], "--run-timeout -5.0: must be a positive"),
        "ready timeout nan": (["--dataset", str(ds), "--ready-timeout", "nan"], "--ready-timeout nan: must be"),
    }


BAD_CASES = ["malformed", "binary", "plans 0", "no --target", "missing --target", "unequal plans",
             "short target", "log dir", "seed", "lease 0", "run timeout 0", "run timeout -5", "ready timeout nan"]


@pytest.mark.starts_no_swarm
@pytest.mark.parametrize("case", BAD_CASES)
def test_swarm_up_checks_inputs_before_starting_anything(tmp_path, case):
    args, words = _bad_datasets(tmp_path)[case]
    res = dorl("swarm", "up", *args, "--iterations", "2", check=False, timeout=60)
    assert res.returncode == 2, res.stderr
    assert words in res.stderr and "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "did not" not in res.stderr  # refused up front: no router or agent was started
    assert not processes_mentioning(str(tmp_path))


@pytest.mark.starts_no_swarm
def test_fault_plans_that_would_be_dropped_or_are_not_text(tmp_path):
    ds = write_synthetic_dataset(tmp_path / "ds", agents=2, plans=2, dim=8)
    late = tmp_path / "late.toml"
    late.write_text('[[fault]]\naction = "kill"\nat_iteration = 1\nrun = 5\nagents = [0]\n')
    res = dorl("swarm", "up", "--dataset", str(ds), "--runs", "1", "--faults", str(late), check=False, timeout=60)
    assert res.returncode == 2 and f"{late}: fault #1 (kill) is for run 5, but --runs 1" in res.stderr
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"seed = 1 # \xff\n")
    res = dorl("swarm", "up", "--dataset", str(ds), "--faults", str(binary), check=False, timeout=60)
    assert res.returncode == 2 and f"{binary}: not UTF-8 text" in res.stderr, res.stderr


@pytest.mark.starts_no_swarm
def test_swarm_run_checks_its_numbers_first():
    # a router that is not there: the checks come before any connection is tried
    for args, words in [(["--run-timeout", "0"], "--run-timeout 0.0"), (["--seed", str(-2**63 - 1)], "--seed"),
                        (["--plans", "0"], "--plans 0"), (["--lease-ms", "50"], "--lease-ms 50")]:
        res = dorl("swarm", "run", "--connect", "tcp/127.0.0.1:9", "--agents", "2", *args, check=False, timeout=60)
        assert res.returncode == 2 and words in res.stderr, res.stderr


def test_two_swarm_run_triggers_on_one_running_swarm(tmp_path):
    # GIVEN a router and three agents that stay up between triggers
    import sys

    from dorl_runtime.swarm.children import Children
    from dorl_runtime.swarm.processes import free_port

    ds = write_synthetic_dataset(tmp_path / "ds", agents=3, plans=6, dim=32)
    port = free_port()
    env = {**os.environ, "DORL_ZENOH_USER": "dorl", "DORL_ZENOH_PASSWORD": "two-triggers"}
    env.pop("DORL_AGENT_ID", None)
    trigger = dorl_command("swarm", "run", "--connect", f"tcp/127.0.0.1:{port}", "--swarm", "again",
                           "--agents", "3", "--iterations", "4", "--json", "--ready-timeout", "60",
                           "--run-timeout", "30")
    outs = []
    with Children() as kids:
        router = kids.spawn("router", dorl_command("router", "--listen", f"tcp/127.0.0.1:{port}"),
                            env=env, stdout=subprocess.PIPE)
        assert router.proc.stdout.readline().startswith(b"dorl-router ready")
        for i in range(3):
            kids.spawn(f"agent-{i}", [sys.executable, "-m", "dorl_runtime.agent", "--id", str(i), "--swarm", "again",
                                      "--connect", f"tcp/127.0.0.1:{port}", "--dataset", str(ds)], env=env)
        # WHEN `dorl swarm run` triggers twice in a row (the second with two runs)
        for extra in ([], ["--runs", "2"]):
            res = subprocess.run(trigger + extra, env=env, capture_output=True, text=True, timeout=100)
            assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
            outs.append(json.loads(res.stdout)["runs"])
    # THEN every run of both triggers completes, numbered above every run before it
    numbers = [r["run"] for runs in outs for r in runs]
    assert [len(runs) for runs in outs] == [1, 2]
    assert all(r["completed"] and r["survivors"] == [0, 1, 2] for runs in outs for r in runs)
    assert numbers == sorted(set(numbers)), numbers


def _netns_names() -> set[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    return {l.split()[0] for l in out.splitlines() if l.strip()}


@pytest.mark.parametrize("netns", [False, True], ids=["loopback", "netns"])
def test_the_next_start_removes_what_a_killed_orchestrator_left(tmp_path, netns):
    import shutil
    import tempfile

    from dorl_runtime.swarm.netns import netns_supported
    from dorl_runtime.swarm.processes import OWNER_FILE, owner_record

    if netns and not netns_supported():
        pytest.skip("needs root and `ip netns` (network namespaces)")
    ds = write_synthetic_dataset(tmp_path / "ds", agents=4, plans=6, dim=32)
    logs = tmp_path / "logs"
    logs.mkdir()
    # the swarms' temporary folder: short (the router's Unix socket lives there) and this test's own
    scratch = Path(tempfile.mkdtemp(prefix="rp-", dir="/tmp"))
    env = dict(os.environ, TMPDIR=str(scratch))
    extra = ["--netns"] if netns else []
    # a folder a live orchestrator owns (this process), and one whose pid is this process's but
    # whose start time is not: a dead owner whose pid was reused
    live, reused = scratch / "dorl-live-1", scratch / "dorl-reused-1"
    for folder, start_shift in ((live, 0), (reused, 1)):
        folder.mkdir()
        rec = owner_record()
        rec["start"] += start_shift
        (folder / OWNER_FILE).write_text(json.dumps(rec))
    proc = subprocess.Popen(
        dorl_command("swarm", "up", "--dataset", str(ds), "--iterations", "1000000", "--log-dir", str(logs), *extra),
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True, env=env,
    )
    try:
        # GIVEN a swarm in the middle of a very long run
        _wait_swarm_up(logs, ds, agents=4)
        mine = [d for d in scratch.glob("dorl-s*")
                if (d / OWNER_FILE).is_file() and json.loads((d / OWNER_FILE).read_text())["pid"] == proc.pid]
        assert len(mine) == 1, list(scratch.iterdir())
        dead = mine[0]
        assert not reused.exists()  # the swarm's start removed the reused-pid folder already
        namespaces = set((dead / "namespaces").read_text().split()) if netns else set()
        assert len(namespaces) == (5 if netns else 0) and namespaces <= _netns_names()
        # WHEN the orchestrator is killed outright
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        assert _wait_gone(str(ds)) == []
        # THEN its folder (socket, owner file) and its namespaces are left behind
        assert (dead / "router.sock").exists() and (dead / OWNER_FILE).exists()
        assert namespaces <= _netns_names()
        # AND the next start removes them, and nothing a live orchestrator owns
        res = subprocess.run(
            dorl_command("swarm", "up", "--dataset", str(ds), "--iterations", "2", "--json", *extra),
            capture_output=True, text=True, timeout=90, env=env,
        )
        assert res.returncode == 0, res.stderr[-2000:]
        assert not dead.exists()
        assert not namespaces & _netns_names()
        assert live.exists()
        assert sorted(p.name for p in scratch.iterdir()) == ["dorl-live-1"]  # the second left nothing
    finally:
        _kill_swarm(proc, ds)
        for folder in scratch.glob("dorl-s*/namespaces"):
            for ns in set(folder.read_text().split()) & _netns_names():
                subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        shutil.rmtree(scratch, ignore_errors=True)
