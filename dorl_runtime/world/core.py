"""The world service's state machine, sans I/O: episodes, flights, readings, ground truth.

`WorldCore` wraps one `World` of the testbed split the caller chose and plays the part of physics
for a swarm whose drones decide for themselves:

    start_episode(episode, seed) -> EpisodeStart   the public prior every drone starts from
    on_flight(drone, flight) -> Readings | str      a drone's own readings, or why it is refused
    close_period(reason) -> PeriodOutcome           the period's truth, drones that did not fly missing
    take_closed() -> [ClosedPeriod]                 periods closed since the last call (to report)
    summary() -> dict                               the episode's ground truth once it is done

A period closes by itself when every drone of the episode has flown, or when the driver says so
(its timeout), or when a flight of the next period arrives: the swarm has moved on, so whoever
has not flown by then did not take off (a dead drone must not cost the survivors a period).
With every flight in, the outcome is `World.execute` of exactly the plans the drones flew, in
drone id order, so the metrics are bit-identical to the in-process world's. A drone flies once a
period: the same flight asked again (its reply was late or lost) is answered again, any other
second flight is refused.

Errors say whose fault they are: a drone's bad flight is a refusal (a reason string, counted
in `refused`) and never raises; misuse by the driver (an old episode number, closing a period of
no episode) raises `WorldCoreError`.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from dorl_runtime.agent.world_protocol import EpisodeStart, Flight, Readings
from dorl_runtime.config import ScenarioConfig
from dorl_runtime.env.episodes import EpisodeResult
from dorl_runtime.env.world import PREDICTION_LAGS, Execution, PeriodOutcome, World


class WorldCoreError(RuntimeError):
    """The driver misused the core (not a drone's fault: those are refusals)."""


@dataclass(frozen=True)
class ClosedPeriod:
    """One closed period, for the driver's period report."""

    episode: int
    t: int
    outcome: PeriodOutcome
    missing: tuple[int, ...]  # drones that did not fly
    reason: str  # "all-flew", "next-period", or what the driver gave (its "timeout")

    def report(self) -> dict:
        return {
            "episode": self.episode, "t": self.t, "period": int(self.outcome.period),
            "metrics": self.outcome.metrics.as_dict(), "missing": list(self.missing), "reason": self.reason,
        }


@dataclass(frozen=True)
class CoreState:
    episode: int | None  # None before the first episode
    t: int  # index of the open period within the episode (= periods once done)
    flown: frozenset[int]  # drones that flew the open period
    done: bool  # no episode, or the current one has closed its last period


@dataclass
class _Episode:
    episode: int
    seed: int
    start: EpisodeStart
    t: int = 0
    flights: dict[int, Flight] = field(default_factory=dict)  # of the open period, by drone
    answered: dict[int, tuple[Flight, Readings]] = field(default_factory=dict)  # each drone's last
    repeated: int = 0
    outcomes: list[PeriodOutcome] = field(default_factory=list)
    missing: list[tuple[int, ...]] = field(default_factory=list)


def seed_history(values: np.ndarray, start: int, lags: int = PREDICTION_LAGS) -> np.ndarray:
    """What the swarm knows of the `lags` periods before `start`, newest first (the periods before
    the testbed's first repeat it), as the world's predictor is seeded."""
    idx = np.maximum(start - 1 - np.arange(lags), 0)
    return np.asarray(values[idx], dtype=np.float64)


def same_flight(a: Flight, b: Flight) -> bool:
    return (
        (a.episode, a.t, a.origin, a.dest, a.cost) == (b.episode, b.t, b.origin, b.dest, b.cost)
        and np.array_equal(a.ones, b.ones) and np.array_equal(a.visits, b.visits)
    )


def check_flight(flight: Flight, cells: int, slots: int, stations: int) -> str | None:
    """Why a flight's own fields are impossible on this map, or None; (label, detail) as one string."""
    ones = np.asarray(flight.ones)
    if ones.size and (int(ones.min()) < 0 or int(ones.max()) >= cells * slots):
        return f"bad-ones: cell-minute indices outside [0, {cells * slots})"
    if np.unique(ones).size != ones.size:
        return "bad-ones: a cell-minute is listed twice"
    if not 0 <= flight.dest < stations:
        return f"bad-dest: station {flight.dest} outside [0, {stations})"
    if not 0.0 <= flight.cost <= 1.0:
        return f"bad-cost: {flight.cost!r} is not a battery fraction in [0, 1]"
    visits = np.asarray(flight.visits)
    if visits.size and (int(visits.min()) < 0 or int(visits.max()) >= cells):
        return f"bad-visits: cells outside [0, {cells})"
    return None


class WorldCore:
    def __init__(self, cfg: ScenarioConfig, values: np.ndarray) -> None:
        self.cfg = cfg
        self.world = World(cfg, values, generate_plans=False)
        self.drones = tuple(range(cfg.drones))  # drone id u is row u of the world
        self.refused: Counter[str] = Counter()
        self._ep: _Episode | None = None
        self._last_episode = -1
        self._closed: list[ClosedPeriod] = []

    # --- episodes -------------------------------------------------------------------------------

    def start_episode(self, episode: int, seed: int) -> EpisodeStart:
        """Reset the world for `episode` (its start period drawn from `seed` as `World.reset` does);
        an unfinished episode is abandoned."""
        if episode <= self._last_episode:
            raise WorldCoreError(f"episode {episode} is not above the last one started, {self._last_episode}")
        self.world.reset(seed=seed)
        start = int(self.world.start)
        msg = EpisodeStart(
            episode=episode, seed=seed, start=start, periods=self.cfg.periods, drones=self.drones,
            history=seed_history(self.world.values, start),
            coef=np.asarray(self.world.coef, dtype=np.float64),
        )
        self._ep = _Episode(episode, seed, msg)
        self._last_episode = episode
        self.refused = Counter()
        self._closed.clear()
        return msg

    @property
    def world_shape(self) -> tuple[int, int, int]:
        """(past periods K, cells N, slots S): the shape of an episode start's history."""
        return PREDICTION_LAGS, self.world.N, self.world.S

    @property
    def current_start(self) -> EpisodeStart | None:
        """The EpisodeStart of the current episode (to send again to a drone that missed it)."""
        return self._ep.start if self._ep is not None else None

    @property
    def state(self) -> CoreState:
        ep = self._ep
        if ep is None:
            return CoreState(None, 0, frozenset(), True)
        return CoreState(ep.episode, ep.t, frozenset(ep.flights), ep.t >= self.cfg.periods)

    # --- flights --------------------------------------------------------------------------------

    def on_flight(self, drone: int, flight: Flight) -> Readings | str:
        """The readings of the drone's own cell-minutes, or a refusal "label: detail".

        The same flight again (a drone asks again when a reply is late or lost) gets the same
        readings, even once its period has closed; another flight of the same period is refused."""
        repeat = self._repeat(drone, flight)
        if repeat is not None:
            self._ep.repeated += 1
            return repeat
        reason = self._misfit(drone, flight)
        if reason is None and flight.t == self._ep.t + 1:
            # checked first: a malformed or stale flight must not close a period
            self.close_period("next-period")
        if reason is None:
            reason = self._out_of_turn(drone, flight)
        if reason is not None:
            self.refused[reason.split(":", 1)[0]] += 1
            return reason
        ep = self._ep
        ep.flights[drone] = flight
        values = self.world.values[self.world.period].ravel()[np.asarray(flight.ones, dtype=np.int64)]
        readings = Readings(ep.episode, flight.t, np.asarray(values, dtype=np.float64))
        ep.answered[drone] = (flight, readings)
        if len(ep.flights) == len(self.drones):
            self.close_period("all-flew")
        return readings

    def _repeat(self, drone: int, flight: Flight) -> Readings | None:
        ep = self._ep
        last = ep.answered.get(drone) if ep is not None else None
        return last[1] if last is not None and same_flight(last[0], flight) else None

    def _misfit(self, drone: int, flight: Flight) -> str | None:
        """Why the flight fits neither the episode, its periods nor the map (state unchanged)."""
        ep = self._ep
        if ep is None:
            return "no-episode: no episode has started"
        if flight.episode != ep.episode:
            return f"other-episode: flight of episode {flight.episode}, the world runs {ep.episode}"
        if drone not in self.drones:
            return f"not-flying: drone {drone} is not one of this episode's {len(self.drones)} drones"
        if flight.t >= self.cfg.periods:
            return f"no-such-period: t={flight.t}, the episode has {self.cfg.periods} periods"
        if flight.t < ep.t:
            return f"period-closed: t={flight.t} is closed, the world is at t={ep.t}"
        if flight.t > ep.t + 1:
            return f"period-not-reached: t={flight.t}, the world is at t={ep.t}"
        return check_flight(flight, self.world.N, self.world.S, self.world.M)

    def _out_of_turn(self, drone: int, flight: Flight) -> str | None:
        """Why the drone may not fly this flight now: it has flown, or it is somewhere else."""
        if drone in self._ep.flights:
            return f"already-flew: drone {drone} has flown t={flight.t}"
        at = int(self.world.stations[drone])
        if flight.origin != at:
            return f"teleport: drone {drone} is at station {at}, not {flight.origin}"
        return None

    # --- periods --------------------------------------------------------------------------------

    def close_period(self, reason: str = "timeout") -> PeriodOutcome:
        """Close the open period with the drones that flew; the others did not take off (no
        cell-minutes, no energy, still at their station, no visits)."""
        ep = self._ep
        if ep is None or ep.t >= self.cfg.periods:
            raise WorldCoreError("no open period to close: no episode is running")
        stations = self.world.stations
        flights = [ep.flights.get(u) for u in self.drones]
        empty_ones, empty_visits = np.zeros(0, dtype=np.int32), np.zeros(0, dtype=np.int64)
        plans = Execution(
            ones=tuple(f.ones if f else empty_ones for f in flights),
            cost=np.array([f.cost if f else 0.0 for f in flights], dtype=np.float64),
            dest=np.array([f.dest if f else int(stations[u]) for u, f in zip(self.drones, flights)], dtype=np.int64),
            visits=tuple(f.visits if f else empty_visits for f in flights),
        )
        outcome = self.world.execute(plans)
        missing = tuple(u for u, f in zip(self.drones, flights) if f is None)
        self._closed.append(ClosedPeriod(ep.episode, ep.t, outcome, missing, reason))
        ep.outcomes.append(outcome)
        ep.missing.append(missing)
        ep.flights = {}
        ep.t += 1
        return outcome

    def take_closed(self) -> list[ClosedPeriod]:
        closed, self._closed = self._closed, []
        return closed

    # --- ground truth ---------------------------------------------------------------------------

    def summary(self) -> dict:
        """The finished episode's ground truth, in plain msgpack/JSON values."""
        ep = self._ep
        if ep is None or ep.t < self.cfg.periods:
            raise WorldCoreError("the episode is not over: no summary yet")
        result = EpisodeResult("world", ep.seed, tuple(ep.outcomes))
        metrics = result.mean_metrics()
        return {
            "episode": ep.episode, "seed": ep.seed, "start": ep.start.start, "periods": self.cfg.periods,
            "metrics": metrics,
            "per_period": [o.metrics.as_dict() for o in ep.outcomes],
            # string keys: msgpack's strict_map_key (its default) and JSON both want them
            "missing": {str(t): list(m) for t, m in enumerate(ep.missing) if m},
            "station_energy_j": [float(x) for x in result.station_energy_j()],
            "battery_left": metrics["battery_left"],
            "trajectories": [trajectories(o) for o in ep.outcomes],
            "refused": dict(self.refused),
            "repeated": ep.repeated,  # flights asked again and answered again (not flown twice)
        }


def trajectories(outcome: PeriodOutcome) -> list[dict]:
    """Where each drone went in one period: origin and destination stations, cells in order."""
    return [
        {"drone": u, "origin": int(o), "dest": int(d), "visits": [int(c) for c in v]}
        for u, (o, d, v) in enumerate(zip(outcome.origin, outcome.dest, outcome.visits))
    ]
