"""`dorl swarm fly`: real drone processes, a real world service and a real router on loopback fly
the episodes of `dorl evaluate` — the same metrics, to the last bit, for the same seeds."""

from __future__ import annotations

import json

import pytest

from cli_helpers import dorl, processes_mentioning

SMALL = ["--periods", "2", "--seeds", "2"]


def fly(method: str, *extra: str) -> dict:
    proc = dorl("swarm", "fly", "--agents", "3", "--method", method, *SMALL, *extra, "--json", timeout=300)
    return json.loads(proc.stdout)


def evaluate(method: str) -> dict:
    proc = dorl("evaluate", "--method", method, "--drones", "3", *SMALL, "--json")
    return json.loads(proc.stdout)


@pytest.mark.parametrize("method", ["do-rl", "epos", "greedy"])
def test_fly_equals_evaluate(method):
    got = fly(method)
    want = evaluate(method)
    assert got["method"] == method and got["seeds"] == 2 and got["drones"] == 3
    assert got["metrics"] == want["metrics"], "a swarm of drone processes flies the in-process episodes exactly"
    comm = got["communication"]["by_kind"]
    assert comm["observation"]["messages"] > 0 and comm["world"]["messages"] > 0
    if method == "greedy":
        assert comm["epos"]["messages"] == 0, "greedy drones do not coordinate"
    else:
        assert comm["epos"]["messages"] > comm["observation"]["messages"], "40 EPOS iterations against one round"
    assert comm["transitions"]["messages"] == 0 and comm["weights"]["messages"] == 0
    wire = got["communication"]["wire_bytes"]
    assert wire["total"] > 0
    # every TCP link to the router is named by the process that holds it; the world's carries its
    # messages once each (an episode start is fanned out to the drones by the router)
    links = wire["by_link"]
    assert set(links) == {"drones", "world"}, links
    assert sum(row["total"] for row in links.values()) == wire["total"]
    assert 0 < links["world"]["total"] < links["drones"]["total"]
    assert got["timeouts"] == {}
    assert all(not any(e["missing"].values()) for e in got["episodes"])


def test_fly_refuses_bad_options_before_starting():  # on the lane: it checks that no agent runs anywhere
    proc = dorl("swarm", "fly", "--method", "greedy", "--policy", "x.npz", check=False)
    assert proc.returncode == 2 and "greedy method flies no policy" in proc.stderr
    proc = dorl("swarm", "fly", "--policy", "nowhere.npz", check=False)
    assert proc.returncode == 2 and "nowhere.npz" in proc.stderr
    proc = dorl("swarm", "fly", "--set", "grid.rows=5", check=False)
    assert proc.returncode == 2
    assert not processes_mentioning("dorl_runtime.agent --id")
