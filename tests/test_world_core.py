"""The world service's sans-I/O core: an episode flown through it gives exactly the in-process
world's ground truth, every flight it cannot accept is refused with a counted reason, and a
drone that does not fly is recorded as missing."""

from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest

from dorl_runtime.agent.world_protocol import Flight, Readings
from dorl_runtime.config import ScenarioConfig
from dorl_runtime.env.baselines import greedy_execution
from dorl_runtime.env.episodes import run_episode
from dorl_runtime.env.grid import N_ACTIONS
from dorl_runtime.env.metrics import METRIC_NAMES
from dorl_runtime.env.prediction import Predictor
from dorl_runtime.env.traffic.testbed import load_testbed
from dorl_runtime.env.world import Execution, World
from dorl_runtime.world.core import WorldCore, WorldCoreError, WorldState, WorldStateError

CFG = ScenarioConfig(drones=5, periods=4, plans={"per_group": 8})
V = load_testbed("dense").values


def flight_of(plans: Execution, u: int, episode: int, t: int, origin: int) -> Flight:
    """Drone u's flight of plans, through the wire as a drone would send it."""
    f = Flight(episode, t, origin, int(plans.dest[u]), float(plans.cost[u]), plans.ones[u], plans.visits[u])
    return Flight.from_body(f.to_body())


def fly_all(core: WorldCore, ref: World, plans: Execution, episode: int, t: int, order=None) -> None:
    """Every drone flies its plan of `plans` (from where the reference world has it)."""
    for u in order if order is not None else range(CFG.drones):
        got = core.on_flight(u, flight_of(plans, u, episode, t, int(ref.stations[u])))
        assert isinstance(got, Readings), got
        assert np.array_equal(got.values, V[ref.period].ravel()[plans.ones[u]].astype(np.float64))


def random_plans(world: World, rng: np.random.Generator) -> Execution:
    """One random plan of a random direction group per drone, from the plans the world generates."""
    acts = rng.integers(N_ACTIONS, size=CFG.drones)
    book = world.plans(acts)
    ids = [book.index(u, int(a), int(rng.integers(CFG.plans.per_group))) for u, a in enumerate(acts)]
    return Execution.from_book(book, ids)


def started(seed: int = 3, episode: int = 1) -> tuple[WorldCore, World]:
    core, ref = WorldCore(CFG, V), World(CFG, V)
    core.start_episode(episode, seed)
    ref.reset(seed=seed)
    return core, ref


# --- the truth is the in-process world's ----------------------------------------------------------


def test_a_greedy_episode_gives_exactly_what_dorl_evaluate_reports():
    # GIVEN the core and an in-process world on the same testbed, seed and plans (greedy's)
    core, ref = WorldCore(CFG, V), World(CFG, V)
    start = core.start_episode(1, seed=7)
    ref.reset(seed=7)
    assert start.start == ref.start and start.drones == tuple(range(CFG.drones))
    ref_outcomes = []
    # WHEN every drone flies its greedy plan, period by period
    while not ref.done:
        plans, t = greedy_execution(ref), ref.t
        fly_all(core, ref, plans, 1, t)
        ref_outcomes.append(ref.execute(plans))
    # THEN every period and the episode mean are bit-identical, and equal `dorl evaluate`'s greedy
    closed = core.take_closed()
    assert [c.reason for c in closed] == ["all-flew"] * CFG.periods
    for c, o in zip(closed, ref_outcomes):
        assert c.outcome.metrics == o.metrics and c.outcome.period == o.period
        assert np.array_equal(c.outcome.rewards, o.rewards) and np.array_equal(c.outcome.aggregate, o.aggregate)
        assert np.array_equal(c.outcome.station_energy_j, o.station_energy_j)
    summary = core.summary()
    assert summary["metrics"] == run_episode(World(CFG, V), "greedy", seed=7).mean_metrics()
    assert core.state.done


def test_plans_from_the_plan_book_in_any_arrival_order_match_bit_for_bit():
    core, ref = started(seed=11)
    rng = np.random.default_rng(0)
    expected = []
    while not ref.done:
        plans, t = random_plans(ref, rng), ref.t
        fly_all(core, ref, plans, 1, t, order=rng.permutation(CFG.drones))
        expected.append(ref.execute(plans).metrics.as_dict())
    assert core.summary()["per_period"] == expected


def test_the_public_prior_lets_a_drone_predict_what_the_world_predicts():
    core, ref = WorldCore(CFG, V), World(CFG, V)
    for episode, seed in enumerate((0, 1, 5)):
        start = core.start_episode(episode, seed)
        ref.reset(seed=seed)
        assert start.history.dtype == np.float64 and start.history.shape == (3, CFG.grid.cells, CFG.timeslots)
        assert np.array_equal(Predictor(start.coef, start.history).current, ref.prediction)


# --- refusals -------------------------------------------------------------------------------------


def good_flight(core: WorldCore, ref: World, u: int = 0, t: int = 0, **change) -> Flight:
    plans = greedy_execution(ref)
    fields = dict(episode=1, t=t, origin=int(ref.stations[u]), dest=int(plans.dest[u]),
                  cost=float(plans.cost[u]), ones=plans.ones[u], visits=plans.visits[u])
    fields.update(change)
    return Flight(**fields)


@pytest.mark.parametrize(("label", "drone", "change"), [
    ("other-episode", 0, {"episode": 2}),
    ("not-flying", CFG.drones, {}),
    ("no-such-period", 0, {"t": CFG.periods}),
    ("period-not-reached", 0, {"t": 2}),
    ("teleport", 1, {"origin": 3}),  # drone 1 starts at station 1
    ("bad-ones", 0, {"ones": np.array([0, CFG.grid.cells * CFG.timeslots], dtype=np.int32)}),
    ("bad-ones", 0, {"ones": np.array([5, 5], dtype=np.int32)}),
    ("bad-dest", 0, {"dest": CFG.stations}),
    ("bad-cost", 0, {"cost": 1.5}),
    ("bad-cost", 0, {"cost": -0.1}),
    ("bad-visits", 0, {"visits": np.array([CFG.grid.cells], dtype=np.int64)}),
])
def test_an_impossible_flight_is_refused_and_counted(label, drone, change):
    core, ref = started()
    got = core.on_flight(drone, good_flight(core, ref, u=min(drone, CFG.drones - 1), **change))
    assert isinstance(got, str) and got.startswith(label + ":"), got
    assert core.refused == {label: 1}
    assert core.state.t == 0 and not core.state.flown  # nothing changed: the period is still open


def test_a_flight_before_any_episode_is_refused():
    core, ref = WorldCore(CFG, V), World(CFG, V)
    ref.reset(seed=3)
    assert core.on_flight(0, good_flight(core, ref)).startswith("no-episode:")
    assert core.state == core.state.__class__(None, 0, frozenset(), True)


def test_a_second_flight_in_one_period_and_a_flight_of_a_closed_period_are_refused():
    core, ref = started()
    assert isinstance(core.on_flight(0, good_flight(core, ref)), Readings)
    assert core.on_flight(0, good_flight(core, ref, cost=0.01)).startswith("already-flew:")
    core.close_period()
    assert core.on_flight(1, good_flight(core, ref, u=1)).startswith("period-closed:")
    assert core.refused == {"already-flew": 1, "period-closed": 1}


def test_the_same_flight_asked_again_is_answered_again_even_after_its_period_closed():
    # a drone asks again when the world's reply is late or lost; it must not lose its readings
    core, ref = started()
    plans = greedy_execution(ref)
    flights = [flight_of(plans, u, 1, 0, int(ref.stations[u])) for u in range(CFG.drones)]
    first = [core.on_flight(u, f) for u, f in enumerate(flights)]  # the last one closes period 0
    assert core.state.t == 1
    again = core.on_flight(4, Flight.from_body(flights[4].to_body()))
    assert again is first[4]
    assert core.refused == {} and len(core.take_closed()) == 1
    changed = Flight(1, 1, flights[0].dest, flights[0].dest, 0.5, flights[0].ones, flights[0].visits)
    assert isinstance(core.on_flight(0, changed), Readings)
    assert core.on_flight(0, Flight(1, 1, changed.origin, changed.dest, 0.25, changed.ones,
                                    changed.visits)).startswith("already-flew:")


# --- missing drones -------------------------------------------------------------------------------


def without(plans: Execution, gone: set[int], stations: np.ndarray) -> Execution:
    """What the world flies when the drones in `gone` do not take off."""
    keep = [u not in gone for u in range(len(plans.ones))]
    return Execution(
        ones=tuple(o if k else np.zeros(0, np.int32) for o, k in zip(plans.ones, keep)),
        cost=np.where(keep, plans.cost, 0.0),
        dest=np.where(keep, plans.dest, stations),
        visits=tuple(v if k else np.zeros(0, np.int64) for v, k in zip(plans.visits, keep)),
    )


def test_a_drone_that_does_not_fly_is_missing_when_the_period_times_out():
    core, ref = started()
    plans = greedy_execution(ref)
    fly_all(core, ref, plans, 1, 0, order=[0, 1, 3, 4])
    stations = ref.stations.copy()
    got = core.close_period("timeout")
    want = ref.execute(without(plans, {2}, stations))
    assert got.metrics == want.metrics and np.array_equal(got.dest, want.dest)
    assert got.dest[2] == stations[2] and got.energy[2] == 0.0 and got.visits[2].size == 0
    [closed] = core.take_closed()
    assert (closed.missing, closed.reason, closed.t) == ((2,), "timeout", 0)
    assert closed.report()["missing"] == [2]
    # the missing drone is still where it was: it leaves from there next period
    assert isinstance(core.on_flight(2, good_flight(core, ref, u=2, t=1)), Readings)


def test_a_flight_of_the_next_period_closes_the_open_one():
    # GIVEN drone 4 died during period 0: the others flew it and moved on
    core, ref = started()
    plans = greedy_execution(ref)
    fly_all(core, ref, plans, 1, 0, order=[0, 1, 2, 3])
    want = ref.execute(without(plans, {4}, ref.stations.copy()))
    # WHEN a survivor flies period 1
    got = core.on_flight(0, good_flight(core, ref, u=0, t=1))
    # THEN period 0 closed without drone 4, and the flight of period 1 is accepted
    assert isinstance(got, Readings) and got.t == 1
    [closed] = core.take_closed()
    assert (closed.missing, closed.reason) == ((4,), "next-period")
    assert closed.outcome.metrics == want.metrics
    assert core.state.t == 1 and core.state.flown == {0}


def test_a_malformed_flight_of_the_next_period_closes_nothing():
    core, ref = started()
    assert core.on_flight(0, good_flight(core, ref, t=1, cost=2.0)).startswith("bad-cost:")
    assert core.state.t == 0 and core.take_closed() == []


# --- the summary ----------------------------------------------------------------------------------


def test_the_episode_summary_is_plain_data_with_every_field():
    core, ref = started(seed=4, episode=9)
    core.on_flight(0, good_flight(core, ref, episode=2))  # refused: counted in the summary
    for t in range(CFG.periods):
        plans = greedy_execution(ref)
        order = [u for u in range(CFG.drones) if (t, u) != (1, 3)]  # drone 3 misses period 1
        for u in order:
            assert isinstance(core.on_flight(u, flight_of(plans, u, 9, t, int(ref.stations[u]))), Readings)
        if t == 1:
            core.close_period()
        ref.execute(without(plans, {3} if t == 1 else set(), ref.stations.copy()))
    s = core.summary()
    assert (s["episode"], s["seed"], s["start"], s["periods"]) == (9, 4, ref.start, CFG.periods)
    assert set(s["metrics"]) == set(METRIC_NAMES) and len(s["per_period"]) == CFG.periods
    assert s["missing"] == {"1": [3]}
    assert s["battery_left"] == s["metrics"]["battery_left"]
    assert len(s["station_energy_j"]) == CFG.stations and sum(s["station_energy_j"]) > 0
    assert [len(p) for p in s["trajectories"]] == [CFG.drones] * CFG.periods
    assert s["trajectories"][1][3]["visits"] == [] and s["trajectories"][1][3]["origin"] == s["trajectories"][1][3]["dest"]
    assert s["refused"] == {"other-episode": 1} and s["repeated"] == 0
    # plain values: msgpack with its strict defaults and JSON carry it unchanged
    assert msgpack.unpackb(msgpack.packb(s)) == s
    assert json.loads(json.dumps(s)) == s


def test_no_summary_and_no_close_before_their_time():
    core = WorldCore(CFG, V)
    with pytest.raises(WorldCoreError, match="no open period"):
        core.close_period()
    core.start_episode(0, 0)
    with pytest.raises(WorldCoreError, match="not over"):
        core.summary()
    for _ in range(CFG.periods):
        core.close_period()
    assert core.state.done and core.summary()["missing"] == {str(t): list(range(CFG.drones)) for t in range(CFG.periods)}
    with pytest.raises(WorldCoreError, match="no open period"):
        core.close_period()


# --- episode numbering ----------------------------------------------------------------------------


def test_episode_numbers_only_go_up_and_a_new_episode_abandons_the_old():
    core, ref = started(episode=5)
    core.on_flight(0, good_flight(core, ref, episode=5))
    for old in (5, 4):
        with pytest.raises(WorldCoreError, match=f"episode {old} is not above the last one started, 5"):
            core.start_episode(old, 0)
    start = core.start_episode(6, 3)
    assert start.episode == 6 and core.state == core.state.__class__(6, 0, frozenset(), False)
    assert core.current_start is start


# --- drones that leave ------------------------------------------------------------------------------


def test_a_period_closes_as_soon_as_the_drones_that_can_still_fly_have_flown():
    # GIVEN drone 2 leaves (its process died) during period 0, before flying it
    core, ref = started()
    plans = greedy_execution(ref)
    fly_all(core, ref, plans, 1, 0, order=[0, 1, 3])
    assert core.depart(2) and not core.depart(2)  # a repeated departure changes nothing
    assert core.state.t == 0 and core.state.departed == {2}
    # WHEN the last survivor flies, THEN the period closes at once, without drone 2
    fly_all(core, ref, plans, 1, 0, order=[4])
    want = ref.execute(without(plans, {2}, ref.stations.copy()))
    [closed] = core.take_closed()
    assert (closed.missing, closed.reason) == ((2,), "survivors-flew")
    assert closed.outcome.metrics == want.metrics
    # AND every later period waits for the survivors only
    plans = greedy_execution(ref)
    fly_all(core, ref, plans, 1, 1, order=[0, 1, 3, 4])
    assert [(c.t, c.missing, c.reason) for c in core.take_closed()] == [(1, (2,), "survivors-flew")]


def test_a_departure_closes_the_period_the_others_have_flown_already():
    core, ref = started()
    fly_all(core, ref, greedy_execution(ref), 1, 0, order=[0, 1, 2, 3])
    assert core.take_closed() == []
    core.depart(4)
    assert [(c.missing, c.reason) for c in core.take_closed()] == [((4,), "survivors-flew")]


def test_drones_absent_at_the_start_are_not_waited_for_and_with_none_left_the_episode_ends():
    core = WorldCore(CFG, V)
    core.start_episode(0, 3, absent=[1, 3, 99])  # 99 is no drone of the scenario: ignored
    assert core.state.departed == {1, 3}
    for u in (0, 2, 4):
        core.depart(u)
    # nobody is left to fly: every period closes, all missing, and the summary says why
    assert core.state.done
    s = core.summary()
    assert s["closed_by"] == ["no-drone-left"] * CFG.periods and s["departed"] == list(range(CFG.drones))
    assert core.depart(0) is False  # after the episode: nothing to leave


# --- the state a restarted world resumes from --------------------------------------------------------


def fly_greedy_period(core: WorldCore, ref: World, episode: int, order=None) -> Execution:
    plans = greedy_execution(ref)
    fly_all(core, ref, plans, episode, ref.t, order=order)
    return plans


def test_a_restored_core_finishes_the_episode_exactly_as_the_uninterrupted_one(tmp_path):
    # GIVEN a world that wrote its state as it went: one period closed (drone 3 gone in it),
    # and two flights of the next one answered
    state = WorldState(tmp_path / "world.json")
    core, ref = started(seed=6, episode=2)

    def persist() -> None:
        snapshot, entries = core.take_persist()
        state.save(snapshot) if snapshot is not None else state.append(entries)

    persist()
    plans = fly_greedy_period(core, ref, 2, order=[0, 1, 2])
    persist()
    core.depart(3)
    fly_all(core, ref, plans, 2, 0, order=[4])
    persist()
    ref.execute(without(plans, {3}, ref.stations.copy()))
    plans = greedy_execution(ref)
    answered = [core.on_flight(u, flight_of(plans, u, 2, 1, int(ref.stations[u]))) for u in (0, 1)]
    persist()
    assert state.entries_path.read_bytes().count(b"\n") == 2  # the two flights since the snapshot
    # WHEN the process dies and a new core picks the state up
    again = WorldCore(CFG, V)
    again.restore(*state.load())
    # THEN it is where the old one was: period 1 open with drones 0 and 1 flown, drone 3 gone
    assert again.state == core.state and again.current_start.start == ref.start
    assert again.take_closed() == []  # the old world reported those
    # the same flight asked again (its reply was lost with the process) gets the same readings
    repeat = again.on_flight(0, flight_of(plans, 0, 2, 1, int(ref.stations[0])))
    assert np.array_equal(repeat.values, answered[0].values)
    # AND the rest of the episode gives the uninterrupted world's truth to the bit
    for c in (core, again):
        fly_all(c, ref, plans, 2, 1, order=[2, 4])
    ref.execute(without(plans, {3}, ref.stations.copy()))
    while not ref.done:
        plans = greedy_execution(ref)
        for c in (core, again):
            fly_all(c, ref, plans, 2, ref.t, order=[0, 1, 2, 4])
        ref.execute(without(plans, {3}, ref.stations.copy()))
    a, b = core.summary(), again.summary()
    assert b["metrics"] == a["metrics"] and b["per_period"] == a["per_period"]
    assert b["missing"] == a["missing"] == {str(t): [3] for t in range(CFG.periods)}
    assert b["closed_by"] == a["closed_by"] == ["survivors-flew"] * CFG.periods
    assert b["repeated"] == 1 and a["repeated"] == 0


def test_a_snapshot_holds_what_the_entries_said_and_a_torn_last_line_is_dropped(tmp_path):
    state = WorldState(tmp_path / "w.json")
    assert state.load() is None  # no state yet: a fresh world
    core, ref = started()
    state.save(core.take_persist()[0])
    plans = greedy_execution(ref)
    core.on_flight(0, flight_of(plans, 0, 1, 0, int(ref.stations[0])))
    snapshot, entries = core.take_persist()
    assert snapshot is None and [e["drone"] for e in entries] == [0]
    state.append(entries)
    with open(state.entries_path, "ab") as f:
        f.write(b'{"episode": 1, "t": 0, "drone": 1, "fli')  # the process died writing this line
    again = WorldCore(CFG, V)
    again.restore(*state.load())
    assert again.state.flown == {0}
    # the restored core writes one whole snapshot next, which holds the entry folded in
    snapshot, entries = again.take_persist()
    assert entries == [] and list(snapshot["open"]) == ["0"]
    assert json.loads(json.dumps(snapshot)) == snapshot


@pytest.mark.parametrize(("change", "says"), [
    ({"format": "other"}, "not a world state"),
    ({"scenario": {"drones": 9}}, "another scenario"),
    ({"start": 1}, "starts at period"),
    ({"closed": [{"reason": "all-flew"}]}, "KeyError"),
])
def test_a_state_that_does_not_fit_is_refused_naming_why(change, says):
    core, _ref = started()
    snapshot = {**core.snapshot(), **change}
    fresh = WorldCore(CFG, V)
    with pytest.raises(WorldStateError, match=says):
        fresh.restore(snapshot)
    assert fresh.state.episode is None  # nothing half-restored
    with pytest.raises(WorldCoreError, match="fresh core"):
        core.restore(core.snapshot())


def test_a_damaged_state_file_is_refused(tmp_path):
    path = tmp_path / "w.json"
    path.write_text("{not json")
    with pytest.raises(WorldStateError, match="not JSON"):
        WorldState(path).load()
