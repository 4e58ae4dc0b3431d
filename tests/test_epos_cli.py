"""`dorl epos run` through a subprocess, as a user runs it."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "examples" / "epos-tiny"


_ENTRY = "import sys; from dorl_runtime.cli.main import main; sys.exit(main(sys.argv[1:]))"  # the console script


def _dorl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", _ENTRY, "epos", "run", *args],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)


def test_json_output():
    proc = _dorl("--dataset", str(TINY), "--iterations", "5", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    for key in ("global_cost", "local_cost", "unfairness", "selected", "messages", "bytes", "wall_s"):
        assert key in out
    assert len(out["global_cost"]) == len(out["selected"]) == 5
    assert all(len(s) == 12 for s in out["selected"])
    assert out["messages"] == 5 * 2 * (12 - 1)
    assert out["bytes"] > 0
    assert out["global_cost"][-1] <= out["global_cost"][0]


def test_table_output_and_options():
    proc = _dorl("--dataset", str(TINY), "--iterations", "3", "--global-cost", "var", "--local-cost", "index",
                 "--alpha", "0.1", "--beta", "0.2", "--children", "3", "--plans", "4", "--seed", "5",
                 "--engine", "cores")
    assert proc.returncode == 0, proc.stderr
    assert "global cost" in proc.stdout and "messages 66" in proc.stdout


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    (tmp_path / "agent_0.plans").write_text("0.5:1,2\nbroken\n")
    (tmp_path / "x.target").write_text("1,2\n")
    proc = _dorl("--dataset", str(tmp_path))
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0
    assert "agent_0.plans:2" in proc.stderr
    proc = _dorl("--dataset", str(TINY), "--beta", "0.9", "--alpha", "0.5")
    assert proc.returncode == 2 and "alpha + beta" in proc.stderr
    proc = _dorl("--dataset", str(TINY), "--beta", "0.1,0.2")
    assert proc.returncode == 2 and "one per agent" in proc.stderr
