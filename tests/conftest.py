"""Suite-wide set-up: the tests never write into the checkout, and the ones that must not share the
cores with each other, or that share an expensive module fixture, stay on one pytest-xdist worker.

`make test` runs the suite on pytest-xdist workers (`-n auto --dist loadgroup`); a plain
`python3 -m pytest tests/test_x.py` runs in one process and only the working-folder guard applies.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Real swarms: a Zenoh router and agent processes whose failure detection runs on a 1 s liveliness
# lease, fault plans timed in seconds, network namespaces. Two of them side by side on 2 cores can
# starve an agent past its lease, so they run one after another, on one worker (the other worker
# goes on with the rest of the suite).
SWARM_GROUP = "swarm"
SWARM_MODULES = {
    "test_agent_process.py",  # its agent would be seen by test_swarm_fly's check that nothing started
    "test_flight_rejoin.py",
    "test_forkserver.py",  # forks agents, namespaces included: other tests count processes and namespaces
    "test_learner_service.py",  # a learner (torch, both cores in bursts) beside a swarm starves its leases
    "test_swarm_cli.py",
    "test_swarm_deploy.py",
    "test_swarm_faults.py",
    "test_swarm_fly.py",
    "test_swarm_fly_faults.py",
    "test_swarm_netns.py",
    "test_swarm_run.py",
    "test_swarm_train.py",
    "test_swarm_train_faults.py",
    "test_swarm_views_heal.py",
    "test_swarm_sites.py",
    "test_world_service.py",
    "test_zenoh_auth.py",
}
SWARM_TESTS = {"test_examples.py::test_swarm_with_a_fault_plan"}
# Modules whose module-scoped fixture costs seconds (a training run, a formed swarm, a trained
# policy): every test of such a module goes to the same worker, so the fixture is made once.
MODULE_GROUPS = {
    "test_learner_cli.py",  # run_dir: a 4-episode `dorl train` subprocess
    "test_learner_resume.py",  # uninterrupted: an 8-episode training run
    "test_epos_engine.py",
    "test_epos_reference.py",
    "test_traffic_counting.py",  # road: netgenerate
}


def _group(item: pytest.Item) -> str | None:
    name = item.path.name
    base = item.nodeid.split("[", 1)[0]
    if item.get_closest_marker("starts_no_swarm") is not None:
        # a swarm module's check of what is refused before anything starts, or of its logic in
        # memory: nothing on a lease, so it runs beside the rest and off the swarm lane
        return name.removesuffix(".py") if name in MODULE_GROUPS else None
    if name in SWARM_MODULES or any(base.endswith(t) for t in SWARM_TESTS):
        return SWARM_GROUP
    if name in MODULE_GROUPS:
        return name.removesuffix(".py")
    return None


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        group = _group(item)
        if group is not None and item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(group))


# Under pytest-xdist the swarm lane is the suite's critical path (its tests wait on leases and
# fault plans timed in seconds), and the rest only needs the CPU the lane leaves. So the worker
# lowers its own priority while it runs a test off the lane, and the processes such a test starts
# inherit it: on shared cores the lane's drones are not starved (a lease missed is a flaky test)
# and its tests take the time they take alone. Going back to 0 needs root (CAP_SYS_NICE), which
# the namespace tests need anyway; without it a worker stays niced, as both workers then are.
OFF_LANE_NICE = int(os.environ.get("DORL_TEST_OFF_LANE_NICE", "10"))  # 0: every test at the same priority


def _xdist_group(item: pytest.Item) -> str | None:
    marker = item.get_closest_marker("xdist_group")
    if marker is None:
        return None
    return marker.args[0] if marker.args else marker.kwargs.get("name")


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    if "PYTEST_XDIST_WORKER" not in os.environ:
        return
    want = 0 if _xdist_group(item) == SWARM_GROUP else OFF_LANE_NICE
    try:
        if os.getpriority(os.PRIO_PROCESS, 0) != want:
            os.setpriority(os.PRIO_PROCESS, 0, want)
    except OSError:  # not allowed to raise our priority again: stay where we are
        pass


@pytest.fixture(scope="session", autouse=True)
def _work_in_a_temporary_folder(tmp_path_factory: pytest.TempPathFactory):
    """Run every test, and every command it starts, from a temporary folder: whatever writes to a
    relative path (`dorl demo`'s default out/demo, `dorl train`'s runs/) lands there, never in
    the checkout. The tests name the files they read by absolute paths."""
    before = Path.cwd()
    os.chdir(tmp_path_factory.mktemp("cwd"))
    try:
        yield
    finally:
        os.chdir(before)


# `dorl train` on the small scenario the swarm-training tests compare against (3 drones, 2 periods,
# 4 episodes, seed 0, a tiny learner): run once per worker, read by every test that checks a
# swarm learns what `dorl train` learns. The tests only read it.
REFERENCE_SCENARIO = ("--periods", "2", "--seed", "0")
REFERENCE_LEARNER = ("--set", "learner.envs=2", "--set", "learner.workers=0", "--set", "learner.eval_interval=2",
                     "--set", "learner.eval_episodes=2", "--set", "learner.hidden=8", "--set", "learner.epochs=1")


@pytest.fixture(scope="session")
def dorl_train_reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The run folder of `dorl train --drones 3 --episodes 4` on REFERENCE_SCENARIO and
    REFERENCE_LEARNER."""
    from cli_helpers import dorl

    out = tmp_path_factory.mktemp("dorl-train-reference") / "train"
    dorl("train", "--drones", "3", "--episodes", "4", "--out", str(out), "--no-progress",
         *REFERENCE_SCENARIO, *REFERENCE_LEARNER)
    return out
