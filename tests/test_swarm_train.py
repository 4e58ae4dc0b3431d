"""`dorl swarm train`: real learning drone processes, a real learner service, a real world service
and a real router on loopback. In sync mode they learn exactly what `dorl train` learns — the same
policy.npz, array for array, the same train.csv and eval.csv — and in async mode they train
without waiting and count what they send."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from cli_helpers import dorl, processes_mentioning

from dorl_runtime.coordinator.trainer import TIMING_COLUMNS

pytestmark = pytest.mark.timeout(400)

from conftest import REFERENCE_LEARNER as LEARNER, REFERENCE_SCENARIO as SCENARIO


def swarm_train(out, *extra: str) -> dict:
    proc = dorl("swarm", "train", "--agents", "3", "--out", str(out), *SCENARIO, *LEARNER, *extra, "--json",
                timeout=380)
    return json.loads(proc.stdout)


def rows(path) -> list[dict]:
    with path.open(newline="") as f:
        return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in csv.DictReader(f)]


def test_sync_swarm_training_learns_what_dorl_train_learns(tmp_path, dorl_train_reference):
    # GIVEN the same scenario, learner settings and seed, WHEN a swarm trains and `dorl train` trains
    report = swarm_train(tmp_path / "swarm", "--sync", "--episodes", "4")
    train = dorl_train_reference
    # THEN the policies are equal array for array, and so are their training and evaluation logs
    got, want = np.load(tmp_path / "swarm" / "policy.npz"), np.load(train / "policy.npz")
    assert sorted(got.files) == sorted(want.files)
    for name in want.files:
        if name != "__meta__":
            assert np.array_equal(got[name], want[name]), name
    assert str(got["__meta__"]) == str(want["__meta__"])
    assert rows(tmp_path / "swarm" / "train.csv") == rows(train / "train.csv")
    assert (tmp_path / "swarm" / "eval.csv").read_text() == (train / "eval.csv").read_text()
    assert (tmp_path / "swarm" / "checkpoint.pt").is_file()
    # and the report says what ran and what it cost
    assert (report["mode"], report["episodes"], report["episodes_flown"], report["updates"]) == ("sync", 4, 4, 2)
    comm = report["communication"]["by_kind"]
    assert comm["transitions"]["messages"] == 4 * 3 * 2, "one transition per drone and period"
    assert comm["weights"]["messages"] == 3 * 2, "versions 0 and 1 to each of 3 drones (2 arrives after the last episode)"
    assert comm["epos"]["messages"] > 0 and comm["observation"]["messages"] > 0 and comm["world"]["messages"] > 0
    links = report["communication"]["wire_bytes"]["by_link"]
    assert set(links) == {"drones", "world", "learner"} and all(row["total"] > 0 for row in links.values())
    # the learner's link carries the transitions in and the weights out (framing on top)
    assert links["learner"]["to_router"] >= comm["transitions"]["app_bytes"]
    assert report["learner"] == {"refused": {}, "stale": 0, "masked": 0, "episodes_empty": 0}
    assert report["timeouts"] == {} and report["missing"] == 0
    assert report["episodes_per_s"] > 0
    lat = report["weights_latency"]
    assert lat["versions"] >= 1 and 0 <= lat["mean_s"] <= lat["max_s"], "version 1 reached every drone, and when"
    assert not processes_mentioning(str(tmp_path / "swarm"))


def test_async_swarm_training_trains_without_waiting_and_counts(tmp_path):
    report = swarm_train(tmp_path / "run", "--async", "--episodes", "6", "--set", "learner.max_staleness=0")
    assert (report["mode"], report["episodes"], report["updates"]) == ("async", 6, 3)
    learner, flown = report["learner"], report["episodes_flown"]
    # with max_staleness 0 only the newest version's transitions count: an episode begun before
    # the drones got the new version is dropped (its steps counted stale), and the swarm flies on
    # until the learner has its 6 episodes; the one in flight then is refused as the run is over
    assert flown >= 6
    assert set(learner["refused"]) <= {"run-over"}
    assert learner["stale"] == learner["masked"] + 3 * 2 * learner["episodes_empty"]
    assert report["communication"]["by_kind"]["transitions"]["messages"] == flown * 3 * 2
    assert report["communication"]["by_kind"]["weights"]["messages"] >= 3, "at least version 0 to each drone"
    with (tmp_path / "run" / "train.csv").open() as f:
        assert [int(r["episode"]) for r in csv.DictReader(f)] == [2, 4, 6]
    assert (tmp_path / "run" / "policy.npz").is_file()


@pytest.mark.starts_no_swarm
def test_swarm_train_refuses_bad_options_before_starting(tmp_path):
    (tmp_path / "train.csv").write_text("episode\n")
    proc = dorl("swarm", "train", "--out", str(tmp_path), check=False)
    assert proc.returncode == 2 and "already holds a run" in proc.stderr
    proc = dorl("swarm", "train", "--agents", "0", check=False)
    assert proc.returncode == 2 and "--agents 0" in proc.stderr
    proc = dorl("swarm", "train", "--set", "grid.rows=5", "--out", str(tmp_path / "x"), check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert not processes_mentioning(str(tmp_path)), "nothing was started"


@pytest.mark.starts_no_swarm
def test_weights_latency_dates_a_version_by_its_first_report_heard():
    from dorl_runtime.swarm.train import install_waits
    # version 1: the learner's report came first; version 2: drone 0's install overtook it
    published = {0: 0.0, 1: 10.0, 2: 20.5}
    installed = {0: {0: 0.1, 1: 0.2}, 1: {0: 10.2, 1: 10.3}, 2: {0: 20.0, 1: 20.4}, 3: {0: 30.0}}
    waits = install_waits(published, installed, [0, 1])
    assert waits == pytest.approx([0.3, 0.4]), "version 0 is the start; version 3 is not everywhere yet"
    assert all(w >= 0 for w in waits)
