"""Smoke tests: each CLI entry point in a real subprocess, tiny sizes."""

import json

import pytest
from cli_helpers import dorl


def test_help_lists_commands():
    out = dorl("--help").stdout
    for cmd in ("demo", "traffic", "config"):
        assert cmd in out


def test_config_show_and_check(tmp_path):
    assert "plans.reserve" in dorl("config", "show").stdout
    cfg = tmp_path / "c.yaml"
    cfg.write_text("drones: 9\n")
    data = json.loads(dorl("config", "check", "--config", str(cfg), "--set", "periods=4").stdout)
    assert data["drones"] == 9 and data["periods"] == 4


def test_bad_config_value_is_one_clear_line():
    proc = dorl("config", "check", "--set", "stations=7", check=False)
    assert proc.returncode == 2
    assert "stations=7" in proc.stderr and "perfect square" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_demo_json_runs_greedy_on_the_shipped_testbed():
    proc = dorl("--log-json", "demo", "--drones", "4", "--periods", "2", "--json")
    data = json.loads(proc.stdout)
    assert data["drones"] == 4 and data["testbed"] == "dense"
    g = data["methods"]["greedy"]
    assert 0 < g["efficiency"] and 0 < g["energy"] <= 0.75
    # --log-json: every log line on stderr is a JSON object
    lines = [l for l in proc.stderr.splitlines() if l.strip()]
    assert lines and all(json.loads(l)["event"] for l in lines)


def test_demo_refuses_a_missing_testbed(tmp_path):
    proc = dorl("demo", "--testbed", str(tmp_path / "nope.npz"), check=False)
    assert proc.returncode == 2
    assert "nope.npz" in proc.stderr and "Traceback" not in proc.stderr


def test_grid_build_refuses_a_geometry_it_cannot_honour():
    proc = dorl("traffic", "build", "--source", "grid", "--cell", "160", "--periods", "1", check=False)
    assert proc.returncode == 2
    assert "--cell" in proc.stderr and "--keep-dir" in proc.stderr and "Traceback" not in proc.stderr
