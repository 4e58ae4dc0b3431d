"""The world service's state machine, sans I/O: episodes, flights, readings, ground truth.

`WorldCore` wraps one `World` of the testbed split the caller chose and plays the part of physics
for a swarm whose drones decide for themselves:

    start_episode(episode, seed) -> EpisodeStart   the public prior every drone starts from
    on_flight(drone, flight) -> Readings | str      a drone's own readings, or why it is refused
    depart(drone)                                   a drone left (its process or link is gone)
    rejoin(drone, episode, t) -> (start, station) | str   the swarm took a drone back from period t
    close_period(reason) -> PeriodOutcome           the period's truth, drones that did not fly missing
    take_closed() -> [ClosedPeriod]                 periods closed since the last call (to report)
    summary() -> dict                               the episode's ground truth once it is done
    take_persist() -> (snapshot | None, [entry])    what to write to the state file (see below)
    restore(snapshot, entries)                      a new core picks the episode up where it was

A period closes by itself when every drone that can still fly has flown, or when the driver says
so (its timeout), or when a flight of the next period arrives: the swarm has moved on, so
whoever has not flown by then did not take off (a dead drone must not cost the survivors a
period). Every drone of the episode can fly except those gone at its start or since (`depart`:
the driver learns it from liveliness). A drone that comes back mid-episode flies again once the
swarm has taken it back (`rejoin`: from a period that is not closed yet; the swarm's own vote
decides which, agent/flight.py), and until then is missing like any drone gone. With every flight in, the outcome is `World.execute` of exactly the plans
the drones flew, in drone id order, so the metrics are bit-identical to the in-process world's.
A drone flies once a period: the same flight asked again (its reply was late or lost) is
answered again, any other second flight is refused.

State. The world's truth is deterministic given the episode's seed and the flights flown, so its
state is just that: the episode, its seed, the flights of every closed period (with why each
closed) and of the open one, the drones gone. `take_persist` hands the driver a whole snapshot
after an episode start or a period close, and otherwise the entries (flights accepted, drones
gone) since the last one, so that no answered flight is lost with the process; `restore` replays
the closed periods through `World.execute` and is again bit-identical. Plain JSON values only.

Errors say whose fault they are: a drone's bad flight is a refusal (a reason string, counted
in `refused`) and never raises; misuse by the driver (an old episode number, closing a period of
no episode) raises `WorldCoreError`.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dorl_runtime.agent.world_protocol import EpisodeStart, Flight, Readings
from dorl_runtime.atomic import atomic_write
from dorl_runtime.config import ScenarioConfig
from dorl_runtime.env.episodes import EpisodeResult
from dorl_runtime.env.world import PREDICTION_LAGS, Execution, PeriodOutcome, World, WorldError


class WorldCoreError(RuntimeError):
    """The driver misused the core (not a drone's fault: those are refusals)."""


@dataclass(frozen=True)
class ClosedPeriod:
    """One closed period, for the driver's period report."""

    episode: int
    t: int
    outcome: PeriodOutcome
    missing: tuple[int, ...]  # drones that did not fly
    reason: str  # "all-flew", "survivors-flew", "no-drone-left", "next-period", or the driver's ("timeout")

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
    departed: frozenset[int] = frozenset()  # drones gone from the episode (its start, or since)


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
    closed_by: list[str] = field(default_factory=list)  # each closed period's reason
    flown: list[dict[int, Flight]] = field(default_factory=list)  # each closed period's flights
    departed: set[int] = field(default_factory=set)
    back: dict[int, int] = field(default_factory=dict)  # a departed drone → the period it flies again from
    rejoined: dict[int, int] = field(default_factory=dict)  # every rejoin of the episode: drone → period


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
        self._snapshot_due = False  # an episode started or a period closed since the last take_persist
        # since then: (episode, drone, its flight accepted | None: it left), made JSON when taken
        self._entries: list[tuple[int, int, Flight | None]] = []

    # --- episodes -------------------------------------------------------------------------------

    def start_episode(self, episode: int, seed: int, absent: Iterable[int] = ()) -> EpisodeStart:
        """Reset the world for `episode` (its start period drawn from `seed` as `World.reset` does);
        an unfinished episode is abandoned. `absent`: drones known to be gone now, which the
        periods of this episode do not wait for."""
        if episode <= self._last_episode:
            raise WorldCoreError(f"episode {episode} is not above the last one started, {self._last_episode}")
        msg = self._begin(episode, seed)
        self._ep.departed = {u for u in absent if u in self.drones}
        self._snapshot_due = True
        self._close_if_complete()
        return msg

    def _begin(self, episode: int, seed: int) -> EpisodeStart:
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
        self._entries.clear()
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
        return CoreState(ep.episode, ep.t, frozenset(ep.flights), ep.t >= self.cfg.periods, frozenset(ep.departed))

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
        readings = self._readings(flight)
        ep.answered[drone] = (flight, readings)
        self._entries.append((ep.episode, drone, flight))
        self._close_if_complete()
        return readings

    def _readings(self, flight: Flight) -> Readings:
        ep = self._ep
        values = self.world.values[ep.start.start + flight.t].ravel()[np.asarray(flight.ones, dtype=np.int64)]
        return Readings(ep.episode, flight.t, np.asarray(values, dtype=np.float64))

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

    # --- departures -----------------------------------------------------------------------------

    def depart(self, drone: int) -> bool:
        """The drone is gone (its liveliness token, its process): the periods of this episode stop
        waiting for it, and the open one closes if everyone else has flown. False if it changed
        nothing (no episode running, not a drone of it, already gone)."""
        ep = self._ep
        if ep is None or ep.t >= self.cfg.periods or drone not in self.drones or drone in ep.departed:
            return False
        ep.departed.add(drone)
        ep.back.pop(drone, None)
        self._entries.append((ep.episode, drone, None))
        self._close_if_complete()
        return True

    def rejoin(self, drone: int, episode: int, t: int) -> tuple[EpisodeStart, int] | str:
        """A drone the swarm took back flies again from period `t`: the episode's start and the
        station it is at (what a real drone's own memory and GPS would give it), or a refusal
        "label: detail". Until `t` it stays missing."""
        ep = self._ep
        if ep is None:
            reason = "no-episode: no episode has started"
        elif episode != ep.episode:
            reason = f"other-episode: rejoin of episode {episode}, the world runs {ep.episode}"
        elif drone not in self.drones:
            reason = f"not-flying: drone {drone} is not one of this episode's {len(self.drones)} drones"
        elif not ep.t <= t < self.cfg.periods:
            reason = f"period-closed: rejoin at t={t}, the world is at t={ep.t} of {self.cfg.periods}"
        else:
            reason = None
        if reason is not None:
            self.refused[reason.split(":", 1)[0]] += 1
            return reason
        if drone in ep.departed:
            ep.back[drone] = t
            self._readmit()
        ep.rejoined[drone] = t
        self._entries.append((ep.episode, drone, ("rejoin", t)))
        return ep.start, int(self.world.stations[drone])

    def _readmit(self) -> None:
        """Drones whose period to fly again from has come are no longer gone."""
        ep = self._ep
        for u, t in list(ep.back.items()):
            if t <= ep.t:
                ep.departed.discard(u)
                del ep.back[u]

    def _close_if_complete(self) -> None:
        """Close the open period once every drone that can still fly has flown; with none left,
        every remaining period closes (the episode ends with all of them missing, nothing waits)."""
        ep = self._ep
        while ep is not None and ep.t < self.cfg.periods:
            waiting = set(self.drones) - ep.departed
            if not waiting <= set(ep.flights):
                return
            if len(ep.flights) == len(self.drones):
                self.close_period("all-flew")
            else:
                self.close_period("survivors-flew" if waiting else "no-drone-left")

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
        ep.closed_by.append(reason)
        ep.flown.append(ep.flights)
        ep.flights = {}
        ep.t += 1
        self._readmit()
        self._snapshot_due = True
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
            "closed_by": list(ep.closed_by),
            "departed": sorted(ep.departed),
            "rejoined": {str(u): t for u, t in sorted(ep.rejoined.items())},
            "station_energy_j": [float(x) for x in result.station_energy_j()],
            "battery_left": metrics["battery_left"],
            "trajectories": [trajectories(o) for o in ep.outcomes],
            "refused": dict(self.refused),
            "repeated": ep.repeated,  # flights asked again and answered again (not flown twice)
        }


    # --- state ----------------------------------------------------------------------------------

    def take_persist(self) -> tuple[dict | None, list[dict]]:
        """What the state file needs now: a whole snapshot after an episode start or a period close
        (then no entries: the snapshot holds them), else the entries since the last call."""
        entries, self._entries = self._entries, []
        if not self._snapshot_due:
            return None, [_entry_to_json(*e) for e in entries]
        self._snapshot_due = False
        return self.snapshot(), []

    def snapshot(self) -> dict | None:
        """The current episode as plain JSON values (None before the first)."""
        ep = self._ep
        if ep is None:
            return None
        return {
            "format": STATE_FORMAT, "version": STATE_VERSION, "scenario": self._fingerprint(),
            "episode": ep.episode, "seed": ep.seed, "start": ep.start.start, "t": ep.t,
            "closed": [{"reason": r, "flights": _flights_to_json(f)} for r, f in zip(ep.closed_by, ep.flown)],
            "open": _flights_to_json(ep.flights), "departed": sorted(ep.departed),
            "back": {str(u): t for u, t in sorted(ep.back.items())},
            "rejoined": {str(u): t for u, t in sorted(ep.rejoined.items())},
            "repeated": ep.repeated, "refused": dict(self.refused),
        }

    def restore(self, snapshot: dict, entries: Iterable[dict] = ()) -> None:
        """Pick up the episode of `snapshot` (and the entries written after it) on this fresh core:
        the closed periods are flown again through the world, so their truth is the same to the
        bit. Raises WorldStateError naming what does not fit."""
        if self._ep is not None:
            raise WorldCoreError("restore() is for a fresh core; this one already runs an episode")
        try:
            self._restore(snapshot, entries)
        except WorldStateError:
            self._ep, self._last_episode = None, -1
            raise
        except (KeyError, TypeError, ValueError) as err:  # a field missing or of the wrong kind
            self._ep, self._last_episode = None, -1
            raise WorldStateError(f"not a state this world can resume: {type(err).__name__}: {err}") from None

    def _restore(self, snapshot: dict, entries: Iterable[dict]) -> None:
        if snapshot.get("format") != STATE_FORMAT or snapshot.get("version") != STATE_VERSION:
            raise WorldStateError(f"not a world state (format {snapshot.get('format')!r}, "
                                  f"version {snapshot.get('version')!r}; expected {STATE_FORMAT!r} {STATE_VERSION})")
        if snapshot["scenario"] != self._fingerprint():
            raise WorldStateError(f"the state is of another scenario ({snapshot['scenario']}), "
                                  f"this world runs {self._fingerprint()}")
        episode, seed = int(snapshot["episode"]), int(snapshot["seed"])
        self._begin(episode, seed)
        ep = self._ep
        if ep.start.start != snapshot["start"]:
            raise WorldStateError(f"episode {episode} starts at period {ep.start.start} here, "
                                  f"{snapshot['start']} in the state")
        for period in snapshot["closed"]:
            ep.flights = _flights_from_json(period["flights"])
            self.close_period(str(period["reason"]))
        ep.flights = _flights_from_json(snapshot["open"])
        ep.departed = {int(u) for u in snapshot["departed"]}
        ep.back = {int(u): int(t) for u, t in snapshot.get("back", {}).items()}
        ep.rejoined = {int(u): int(t) for u, t in snapshot.get("rejoined", {}).items()}
        for entry in entries:
            if entry.get("episode") != episode:
                continue  # left over from an episode the snapshot has moved past
            if "departed" in entry:
                ep.departed.add(int(entry["departed"]))
                ep.back.pop(int(entry["departed"]), None)
            elif "rejoin" in entry:
                u = int(entry["rejoin"])
                ep.rejoined[u] = int(entry["t"])
                if u in ep.departed:
                    ep.back[u] = int(entry["t"])
                    self._readmit()
            elif entry.get("t") == ep.t and int(entry["drone"]) not in ep.flights:
                ep.flights[int(entry["drone"])] = flight_from_json(entry["flight"])
        for flights in [*ep.flown, ep.flights]:  # each drone's last flight, to answer it again
            for u, f in flights.items():
                ep.answered[u] = (f, self._readings(f))
        ep.repeated = int(snapshot["repeated"])
        self.refused = Counter({str(k): int(v) for k, v in snapshot["refused"].items()})
        self._closed.clear()  # reported by the world that closed them
        self._entries.clear()
        self._snapshot_due = True  # the entries are folded in: one snapshot replaces them
        self._close_if_complete()

    def _fingerprint(self) -> dict:
        """What a state must have been written under to be resumed here."""
        cfg = self.cfg
        return {"drones": cfg.drones, "periods": cfg.periods, "split": cfg.split, "testbed": cfg.testbed,
                "cells": int(self.world.N), "slots": int(self.world.S), "stations": int(self.world.M)}


class WorldStateError(WorldError):
    """A state file that this world cannot resume (another scenario, not a state, damaged)."""


STATE_FORMAT = "dorl-world-state"
STATE_VERSION = 1


def flight_to_json(f: Flight) -> dict:
    return {"episode": f.episode, "t": f.t, "origin": f.origin, "dest": f.dest, "cost": f.cost,
            "ones": [int(x) for x in f.ones], "visits": [int(x) for x in f.visits]}


def flight_from_json(obj: dict) -> Flight:
    # JSON writes a float as its shortest repr, which reads back to the same double
    return Flight(int(obj["episode"]), int(obj["t"]), int(obj["origin"]), int(obj["dest"]), float(obj["cost"]),
                  np.asarray(obj["ones"], dtype=np.int32), np.asarray(obj["visits"], dtype=np.int64))


def _entry_to_json(episode: int, drone: int, flight: Flight | tuple | None) -> dict:
    if flight is None:
        return {"episode": episode, "departed": drone}
    if isinstance(flight, tuple):  # ("rejoin", t)
        return {"episode": episode, "rejoin": drone, "t": flight[1]}
    return {"episode": episode, "t": flight.t, "drone": drone, "flight": flight_to_json(flight)}


def _flights_to_json(flights: dict[int, Flight]) -> dict[str, dict]:
    return {str(u): flight_to_json(f) for u, f in sorted(flights.items())}


def _flights_from_json(obj: dict) -> dict[int, Flight]:
    return {int(u): flight_from_json(f) for u, f in obj.items()}


class WorldState:
    """The state file of `dorl world --state FILE`: the snapshot, written atomically (atomic.py),
    and `FILE.flights`, the entries since it, one JSON line each, appended and flushed before the
    drone's reply goes out. A process that is killed loses nothing the kernel has; the snapshot
    is fsynced, the lines are not (they guard against the service's death, not the machine's,
    and a drone's query must not wait on a disk)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.entries_path = self.path.with_name(self.path.name + ".flights")

    def save(self, snapshot: dict) -> None:
        body = json.dumps(snapshot, separators=(",", ":")).encode()
        atomic_write(self.path, lambda f: f.write(body))
        # after the snapshot: a crash in between leaves lines the snapshot already holds, which
        # restore() skips
        self.entries_path.write_bytes(b"")

    def append(self, entries: list[dict]) -> None:
        if not entries:
            return
        with open(self.entries_path, "ab") as f:
            f.write(b"".join(json.dumps(e, separators=(",", ":")).encode() + b"\n" for e in entries))

    def load(self) -> tuple[dict, list[dict]] | None:
        """(snapshot, entries), or None when there is no state yet. A torn last line (the process
        died writing it) is dropped: its drone never got the reply, and asks again."""
        try:
            text = self.path.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as err:
            raise WorldStateError(f"{self.path}: {err.strerror}") from None
        try:
            snapshot = json.loads(text)
        except ValueError as err:
            raise WorldStateError(f"{self.path}: not a world state (not JSON: {err})") from None
        if not isinstance(snapshot, dict):
            raise WorldStateError(f"{self.path}: not a world state (not a JSON object)")
        entries = []
        try:
            lines = self.entries_path.read_bytes().splitlines()
        except FileNotFoundError:
            lines = []
        for line in lines:
            try:
                entry = json.loads(line)
            except ValueError:
                continue
            if isinstance(entry, dict):
                entries.append(entry)
        return snapshot, entries


def trajectories(outcome: PeriodOutcome) -> list[dict]:
    """Where each drone went in one period: origin and destination stations, cells in order."""
    return [
        {"drone": u, "origin": int(o), "dest": int(d), "visits": [int(c) for c in v]}
        for u, (o, d, v) in enumerate(zip(outcome.origin, outcome.dest, outcome.visits))
    ]
