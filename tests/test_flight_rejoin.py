"""A drone back mid-episode, with real processes — a router, the world service and 4 epos drones
flying 3 periods with a 1 s Zenoh lease: drone 1 frozen (SIGSTOP) as period 1 of episode 0
begins, past its lease, and thawed (SIGCONT) as period 2 begins, while the survivors still fly
episode 0.

The survivors narrow each episode's runs to the drones alive at its start, less every departure
since, so the thawed drone's token coming back puts it into none of their runs by itself; the
thaw lands at the last period, where no vote takes anyone back (agent/flight.py), so it finds
itself behind, abandons episode 0 and flies again from episode 1's start.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from cli_helpers import dorl
from dorl_runtime.agent.envelope import EnvelopeRejected
from dorl_runtime.agent.world_protocol import EpisodeStart
from dorl_runtime.config import apply_overrides, load_config
from dorl_runtime.env.traffic.testbed import load_testbed
from dorl_runtime.methods.evaluation import EvalRequest
from dorl_runtime.methods.registry import evaluate

pytestmark = pytest.mark.timeout(300)
DRONES, PERIODS = 4, 3
PLAN = """
    [[fault]]
    action = "freeze"
    episode = 0
    at_period = 1
    agents = [1]
    [[fault]]
    action = "unfreeze"
    episode = 0
    at_period = 2
    agents = [1]
"""


def seed_metrics(method: str, seed: int) -> dict[str, float]:
    """One seed's metrics as `dorl evaluate` computes them (in-process, the same World)."""
    cfg = apply_overrides(load_config(None), [f"drones={DRONES}", f"periods={PERIODS}"])
    out = evaluate(method, EvalRequest(cfg=cfg, values=load_testbed(cfg.testbed).values, seeds=(seed,)))
    return {name: m["mean"] for name, m in out["metrics"].items()}


def test_a_drone_thawed_mid_episode_stalls_nobody_and_flies_the_next_episode_as_if_nothing_happened(tmp_path):
    # GIVEN drone 1 frozen past its lease in episode 0 and thawed while the survivors fly on
    path = tmp_path / "plan.toml"
    path.write_text(PLAN)
    proc = dorl("swarm", "fly", "--agents", str(DRONES), "--method", "epos", "--periods", str(PERIODS),
                "--seeds", "2", "--lease-ms", "1000", "--faults", str(path), "--json", timeout=280)
    report = json.loads(proc.stdout)
    freeze, thaw = report["faults"]
    assert freeze["applied"] and thaw["applied"] and thaw["landed_episode"] == 0 and thaw["landed_period"] == 2
    assert freeze["undone"] and freeze["undone_episode"] == 0
    first, second = report["episodes"]
    # THEN episode 0 ends with the survivors, each period closed as soon as they had flown: the
    # thawed drone was in none of their runs (no selection or observation run timed out anywhere)
    assert first["closed_by"] == ["all-flew", "survivors-flew", "survivors-flew"]
    assert sorted(first["missing"]) == ["1", "2"] and all(list(m) == ["1"] for m in first["missing"].values())
    assert report["timeouts"] == {}, report["timeouts"]
    # AND episode 1 has every drone again, from its start
    assert second["closed_by"] == ["all-flew"] * PERIODS and second["missing"] == {}
    assert second["accounts"] == list(range(DRONES)) and second["refused"] == {}
    # AND nothing of episode 0 persisted: episode 1 is the fault-free episode of seed 1, to the last bit
    assert second["metrics"] == seed_metrics("epos", second["seed"])


def test_a_drone_thawed_with_periods_left_is_taken_back_at_a_period_of_the_same_episode(tmp_path):
    # GIVEN drone 1 frozen past its 1 s lease at period 1 of an 8-period episode, thawed at period 2
    path = tmp_path / "plan.toml"
    path.write_text(PLAN)
    proc = dorl("swarm", "fly", "--agents", str(DRONES), "--method", "epos", "--periods", "8",
                "--seeds", "2", "--lease-ms", "1000", "--faults", str(path), "--json", timeout=280)
    report = json.loads(proc.stdout)
    first, second = report["episodes"]
    # THEN the survivors voted it back in an observation round and it flew the rest of episode 0
    # with them: missing only between its freeze and the period it was taken back at, no timeout
    [(drone, back)] = first["rejoined"].items()
    assert drone == "1" and 3 <= back <= 7, first
    assert sorted(first["missing"], key=int) == [str(t) for t in range(1, back)]
    assert first["closed_by"][back:] == ["all-flew"] * (8 - back)
    assert first["accounts"] == list(range(DRONES)) and report["timeouts"] == {}, report["timeouts"]
    assert second["missing"] == {} and second["rejoined"] == {}


# --- rejoining at a period: the drone's side, sans I/O ---------------------------------------------


def _fly_period(truth, brains, flying):
    """One period in process: the drones of `flying` select with EPOS over themselves, fly, and sum
    what they sensed; the others stay at their station. The world's truth from World.execute."""
    from dorl_runtime.env.world import Execution
    from dorl_runtime.epos.fast import run_fast
    from dorl_runtime.epos.problem import EposProblem

    members = [brains[u] for u in sorted(flying)]
    for b in members:
        b.decide()
    plans = tuple(b.candidates() for b in members)
    res = run_fast(EposProblem(plans=plans, goal=members[0].goal()), members[0].epos_config())
    flights = {b.id: b.flight(s) for b, s in zip(members, res.final)}
    V = truth.values[truth.period].astype(np.float64).ravel()
    totals = sum(b.observation_plan(V[flights[b.id].ones]).vector(0) for b in members)
    empty = np.zeros(0, dtype=np.int64)
    truth.execute(Execution(
        tuple(flights[u].ones if u in flights else empty.astype(np.int32) for u in range(truth.U)),
        np.array([flights[u].cost if u in flights else 0.0 for u in range(truth.U)]),
        np.array([flights[u].dest if u in flights else int(truth.stations[u]) for u in range(truth.U)]),
        tuple(flights[u].visits if u in flights else empty for u in range(truth.U))))
    for b in members:
        b.land(totals)


def test_a_drone_rejoining_at_a_period_stands_where_the_world_has_it_and_knows_what_the_swarm_knows():
    from dorl_runtime.agent.drone import DroneBrain, DroneError, SwarmKnowledge
    from dorl_runtime.config import ScenarioConfig
    from dorl_runtime.env.world import PREDICTION_LAGS, World

    # GIVEN 4 epos drones; drone 2 flies period 0 and is gone for period 1 (its process died)
    cfg = ScenarioConfig(drones=DRONES, periods=4, split="eval")
    truth = World(cfg, load_testbed(cfg.testbed).values, generate_plans=False)
    truth.reset(seed=3)
    hist = np.maximum(truth.start - 1 - np.arange(PREDICTION_LAGS), 0)
    start = EpisodeStart(0, 3, truth.start, cfg.periods, tuple(range(DRONES)),
                         truth.values[hist].astype(np.float64), truth.coef)
    brains = [DroneBrain(cfg, u, "epos") for u in range(DRONES)]
    for b in brains:
        b.reset(start)
    _fly_period(truth, brains, {0, 1, 2, 3})
    station = brains[2].station  # what the drone itself recorded when it landed period 0
    _fly_period(truth, brains, {0, 1, 3})
    # WHEN its new incarnation rejoins at period 2 from what a member holds, sent over the wire
    body = brains[3].knowledge().to_body()
    back = DroneBrain(cfg, 2, "epos")
    back.rejoin(start, SwarmKnowledge.from_body(body, (PREDICTION_LAGS, back.N, back.S)), station)
    brains[2] = back
    # THEN it sees what the in-process world says drone 2 sees, and holds the swarm's target
    assert back.t == 2 and back.period == truth.period
    assert np.array_equal(back.observation(), truth.observations()[2])
    assert np.array_equal(back.goal(), brains[0].goal()) and back.epos_config() == brains[0].epos_config()
    # AND once it has flown period 2 with the others, it holds what they hold, to the bit
    _fly_period(truth, brains, {0, 1, 2, 3})
    mine, theirs = back.knowledge(), brains[1].knowledge()
    for name in ("history", "current", "target", "last_aggregate"):
        assert np.array_equal(getattr(mine, name), getattr(theirs, name)), name
    assert np.array_equal(back.observation(), truth.observations()[2])
    # AND knowledge of another episode, of the last period or another map is refused
    with pytest.raises(DroneError, match="to rejoin episode 0"):
        DroneBrain(cfg, 2, "epos").rejoin(start, SwarmKnowledge(0, 4, mine.history, mine.current, mine.target,
                                                                mine.last_aggregate), station)
    with pytest.raises(EnvelopeRejected, match="shape"):
        SwarmKnowledge.from_body(body, (PREDICTION_LAGS, back.N + 1, back.S))
