"""`dorl swarm up --scenario FILE`: a scenario's drones and plans turned into an I-EPOS dataset.

Period 0 of the scenario, as the EPOS baseline plays it (§6.2): every drone stands at its start
station (drone u at station u mod M), draws a flying direction at random, and offers that
direction's L plans; the goal is the initial target r (all ones). The dataset is written to a
temporary folder in the reference format, so each agent process reads only its own plans.
"""

from __future__ import annotations

import atexit
import shutil
import tempfile
from pathlib import Path

import numpy as np

from dorl_runtime.config import load_config
from dorl_runtime.env.grid import N_ACTIONS
from dorl_runtime.env.plan_generation import PlanGenerator
from dorl_runtime.epos.dataset import write_dataset


def write_scenario_dataset(scenario: str | Path, folder: Path) -> Path:
    cfg = load_config(scenario)
    rng = np.random.default_rng(cfg.seed)
    stations = np.arange(cfg.drones, dtype=np.int64) % cfg.stations
    book = PlanGenerator(cfg).generate(stations, rng, random_destinations=True)
    directions = rng.integers(0, N_ACTIONS, cfg.drones)
    plans = {}
    for u, a in enumerate(directions):
        cand = book.candidates(u, int(a))
        plans[u] = (cand.dense(), cand.costs)
    goal = np.ones(cfg.grid.cells * cfg.timeslots, dtype=np.int64)
    return write_dataset(folder, plans, goal, target_name="target.target")


def dataset_from_scenario(scenario: str | Path) -> str:
    """A temporary dataset folder for the scenario, removed when the process exits."""
    tmp = Path(tempfile.mkdtemp(prefix="dorl-scenario-"))
    atexit.register(shutil.rmtree, tmp, True)
    return str(write_scenario_dataset(scenario, tmp / "dataset"))
