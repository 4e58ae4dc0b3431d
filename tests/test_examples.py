"""Every script in examples/ runs as a user runs it (a subprocess, the tiniest sizes), and does
what its README line says: checked from the files it writes and the report it prints."""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import processes_mentioning

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
TINY_DATASET = EXAMPLES / "epos-tiny"

pytestmark = pytest.mark.timeout(300)


def _run(script: str, *args: str, cwd: Path, timeout: float = 120, **env: str) -> str:
    """Run examples/<script> with `args` from `cwd`; its stdout. The whole process group is
    stopped on a timeout, so that no router or agent outlives a failed test."""
    cmd = ["bash" if script.endswith(".sh") else sys.executable, str(EXAMPLES / script), *args]
    full_env = {**os.environ, "DORL": f"{sys.executable} -m dorl_runtime", **env}
    proc = subprocess.Popen(cmd, cwd=cwd, env=full_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGTERM)  # the swarm stops its router and agents on SIGTERM
        try:
            proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
        pytest.fail(f"{script} ran past {timeout} s")
    assert proc.returncode == 0, f"{script} exited {proc.returncode}:\n{err[-3000:]}"
    return out



def test_every_example_script_is_run_here_and_written_alike():
    scripts = {p.name for p in EXAMPLES.iterdir() if p.suffix in (".sh", ".py")}
    tested = set(re.findall(r'_run\(\s*"([^"]+)"', Path(__file__).read_text()))
    assert scripts - tested == set(), "an example without a test in tests/test_examples.py"
    assert tested <= scripts
    readme = (EXAMPLES / "README.md").read_text()
    for name in scripts:
        assert f"`{name}`" in readme, f"{name} has no line in examples/README.md"
        text = (EXAMPLES / name).read_text()
        if name.endswith(".sh"):
            lines = text.splitlines()
            assert lines[0] == "#!/usr/bin/env bash", name
            assert all(line.startswith("# ") for line in lines[1:4]) and not lines[4].startswith("#"), name
            assert "set -euo pipefail" in text and '"${DORL:-dorl}"' in text, name
            assert os.access(EXAMPLES / name, os.X_OK), f"{name} is not executable"


def test_build_testbed(tmp_path):
    out = _run("build_testbed.sh", str(tmp_path / "tb"), cwd=tmp_path, PERIODS="1", WARMUP="0")
    with np.load(tmp_path / "tb" / "testbed.npz", allow_pickle=False) as npz:
        values = npz["values"]
    assert values.shape == (1, 64, 30)
    info = json.loads((tmp_path / "tb" / "info.json").read_text())
    assert info["shape"] == [1, 64, 30]
    assert info["total"] == sum(info["per_period"]) == int(values.sum()) > 0
    assert info["vehicles_per_hour"] > 0
    prov = info["provenance"]
    assert (prov["source"], prov["variant"], prov["start_clock"]) == ("grid", "sparse", "08:00")
    assert "grid (sparse)" in out and "1 periods × 64 cells" in out  # `dorl traffic info` printed it


def test_epos_dataset_python_and_cli_select_the_same_plans(tmp_path):
    py_out = _run("epos_dataset.py", str(TINY_DATASET), str(tmp_path / "py"), "--iterations", "12", cwd=tmp_path)
    sh_out = _run("epos_dataset.sh", str(tmp_path / "sh"), cwd=tmp_path, ITERATIONS="12")
    py = json.loads((tmp_path / "py" / "result.json").read_text())
    sh = json.loads((tmp_path / "sh" / "result.json").read_text())
    # GIVEN 12 agents with 8 plans each, 12 iterations
    assert py["agent_ids"] == list(range(12))
    assert len(py["global_cost"]) == 12 and len(py["selected"]) == 12
    assert all(len(s) == 12 and all(0 <= p < 8 for p in s) for s in py["selected"])
    # THEN the global cost never rises and ends well below where it started (no local cost weight)
    costs = py["global_cost"]
    assert all(b <= a for a, b in zip(costs, costs[1:])) and costs[-1] < 0.5 * costs[0]
    # AND the API and the CLI agree, and both print what they computed
    assert (sh["global_cost"], sh["selected"]) == (costs, py["selected"])
    final = py["selected"][-1]
    printed = [int(p) for _, p in re.findall(r"agent\s+(\d+)\s+plan (\d+)", py_out)]
    assert printed == final
    assert f"iteration  11  global cost {costs[-1]:.6g}" in py_out
    assert "(agents in id order): " + " ".join(map(str, final)) in sh_out
    assert f"{costs[-1]:.6g}" in sh_out  # the table's last row


def test_swarm_with_a_fault_plan(tmp_path):
    out = tmp_path / "swarm"
    report = _run("swarm_faults.sh", str(out), cwd=tmp_path, timeout=150)  # 5 agents: the fewest that resume
    assert (out / "report.txt").read_text() == report
    runs = report.split("\nrun ")[1:]
    assert len(runs) == 2, report
    # GIVEN agent 1 killed and agent 2 frozen in run 0: the run completes with the other three
    first, second = runs
    assert first.startswith("0: completed with 3 of 5 agents"), report
    iterations = re.search(r"\((\d+) iterations, \d+ redone\)", first)
    assert iterations and int(iterations[1]) >= 300, report  # a repaired iteration may be redone
    assert "fault-free run, same seed, 5 agents: final global cost" in first
    kill = re.search(r"fault #1 kill \[1\]: applied at [\d.]+ s, iteration (\d+); detect ([\d.]+) s, view agreed ([\d.]+) s", first)
    freeze = re.search(r"fault #2 freeze \[2\]: applied at [\d.]+ s, iteration (\d+); detect ([\d.]+) s, view agreed ([\d.]+) s", first)
    assert kill and freeze, report
    assert abs(int(kill[1]) - 3) <= 1 and abs(int(freeze[1]) - 10) <= 1, report  # each lands when planned
    assert float(kill[2]) < 3.0  # a dead socket is seen at once
    assert 0.5 < float(freeze[2]) < 6.0  # a frozen agent only once its 1 s lease runs out
    # THEN the thawed agent takes part in run 1, the killed one does not, and nothing is left running
    assert second.startswith("1: completed with 4 of 4 agents"), report
    assert "agent 1 missing at start: process exited" in second, report
    assert len(list((out / "logs").glob("agent-*.log"))) == 5, "every agent's log kept"
    assert processes_mentioning(str(out)) == []


def test_train_then_evaluate_against_epos_and_greedy(tmp_path):
    out = tmp_path / "te"
    table = _run("train_evaluate.sh", str(out), cwd=tmp_path, timeout=180, EPISODES="4", DRONES="3", PERIODS="2",
                 PLANS="4", ENVS="2", HIDDEN="8", EPOCHS="1", SEEDS="2")
    for f in ("checkpoint.pt", "policy.npz", "train.csv", "eval.csv"):
        assert (out / "run" / f).is_file(), f
    with (out / "run" / "train.csv").open() as f:
        assert [int(r["episode"]) for r in csv.DictReader(f)] == [2, 4]
    results = {m: json.loads((out / f"evaluate-{m}.json").read_text()) for m in ("do-rl", "epos", "greedy")}
    for method, data in results.items():
        assert data["method"] == method and data["seeds"] == 2
        m = data["metrics"]
        assert 0 < m["efficiency"]["mean"] <= 1 and 0 < m["energy"]["mean"] <= 0.75
        assert m["battery_left"]["mean"] == pytest.approx(1 - m["energy"]["mean"])
        assert np.isfinite(m["overall"]["mean"])
        row = re.search(rf"^{method}\s+(-?[\d.]+)\s+([\d.]+)", table, re.M)
        assert row and float(row[1]) == pytest.approx(m["overall"]["mean"], abs=1e-4), table
    # the trained policy evaluated on its own equals the training's last evaluation
    with (out / "run" / "eval.csv").open() as f:
        last = list(csv.DictReader(f))[-1]
    assert int(last["episode"]) == 4
    for name, stat in results["do-rl"]["metrics"].items():
        assert stat["mean"] == pytest.approx(float(last[f"{name}_mean"]), rel=1e-12), name
