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
from cli_helpers import processes_mentioning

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
