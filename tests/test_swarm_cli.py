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
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            ups = [p for p in logs.glob("agent-*.log") if b"agent up" in p.read_bytes()]
            if len(ups) == 4 and len(processes_mentioning(str(ds))) >= 5:
                break
            time.sleep(0.1)  # waiting on other processes' logs: no event to wait on
        else:
            pytest.fail("the swarm did not start")
        # WHEN the orchestrator gets Ctrl-C, or is killed outright
        proc.send_signal(sig)
        proc.wait(timeout=30)
        # THEN no router or agent process is left behind
        assert _wait_gone(str(ds)) == []
        if sig == signal.SIGINT:
            assert proc.returncode == 130
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        for pid in processes_mentioning(str(ds)):
            os.kill(pid, signal.SIGKILL)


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


@pytest.mark.parametrize("case", BAD_CASES)
def test_swarm_up_checks_inputs_before_starting_anything(tmp_path, case):
    args, words = _bad_datasets(tmp_path)[case]
    t0 = time.monotonic()
    res = dorl("swarm", "up", *args, "--iterations", "2", check=False, timeout=60)
    assert res.returncode == 2, res.stderr
    assert words in res.stderr and "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "did not" not in res.stderr  # refused up front: no router or agent was started
    assert time.monotonic() - t0 < 20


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


def test_swarm_run_checks_its_numbers_first():
    # a router that is not there: the checks come before any connection is tried
    for args, words in [(["--run-timeout", "0"], "--run-timeout 0.0"), (["--seed", str(-2**63 - 1)], "--seed"),
                        (["--plans", "0"], "--plans 0"), (["--lease-ms", "50"], "--lease-ms 50")]:
        res = dorl("swarm", "run", "--connect", "tcp/127.0.0.1:9", "--agents", "2", *args, check=False, timeout=60)
        assert res.returncode == 2 and words in res.stderr, res.stderr
