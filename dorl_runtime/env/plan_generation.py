"""Plan generation (§5.2, SPEC §2), vectorised over every plan of every drone at once.

A plan of drone u in direction a: draw |J| distinct cells from the search range K(a), visit them
in the order that makes the whole trip shortest (origin → J → the station nearest the last
visited cell, or a random station for the EPOS baseline; exact, over all orders), then lay out a timeline in whole minutes:

    leg 0 (flying) | hover-sense J_1 | leg 1 | hover-sense J_2 | ... | last leg home

A leg of d metres takes ceil(d / v / 60) timeline minutes; the time in air that is not flying
(waiting out a leg's last minute, sensing) is hovering. Each plan draws its own energy budget
uniformly between the cheapest trip (each visited cell sensed one minute; or `plans.budget_floor`
of the battery, where that is more) and the most the drone may spend (S minutes in air, at most
1 − reserve of the battery); the sensing minutes
are as many as the budget pays for, split evenly over J (the first cells get the remainder).
The plan's cost is exactly E = (C_f·t_f + C_h·t_h)/B of that timeline.

The random numbers come from one generator for all drones, or from one generator per drone
(`env.streams`): then drone u's plans use only its own generator, in the order a call for drone
u alone would draw them, so the vectorised call gives row for row what each drone generates by
itself. A drone generates either all nine direction groups or only the one it chose (`actions`).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.env.energy import PowerModel
from dorl_runtime.env.grid import N_ACTIONS, Grid
from dorl_runtime.env.selection import CandidatePlans, pad_ragged
from dorl_runtime.env.streams import PLANS, drone_stream

Rng = np.random.Generator | Sequence[np.random.Generator]


class PlanGenerationError(ValueError):
    """The scenario allows no feasible plan (the map is too large for the battery or period)."""


@dataclass(frozen=True)
class PlanBook:
    """The plans of every drone for one period, in flat arrays.

    All nine groups (`actions` None): plan p = (u·9 + a)·L + l. Only the group of each drone's
    chosen direction (`actions[u]`): plan p = u·L + l. Its ones (flat indices n·S + s of the
    N×S matrix) are `ones[offsets[p]:offsets[p+1]]`: sparse, since a plan senses at most S
    cell-minutes.
    """

    drones: int
    per_group: int
    cells: int
    slots: int
    ones: np.ndarray  # int32, concatenated flat indices
    offsets: np.ndarray  # int64, (P + 1,)
    cost: np.ndarray  # float64, (P,), fraction of the battery
    origin: np.ndarray  # int64, (P,), departure station
    dest: np.ndarray  # int64, (P,), destination station
    visits: np.ndarray  # int64, (P, |J|), visited cells in visiting order
    sense_min: np.ndarray  # int64, (P, |J|), sensing minutes at each visited cell
    flight_s: np.ndarray  # float64, (P,)
    airtime_min: np.ndarray  # int64, (P,)
    actions: np.ndarray | None = None  # int64, (U,): the one group generated per drone; None: all 9

    def _group_starts(self, drones, actions) -> np.ndarray:
        """First plan of group actions[i] of drone drones[i]; refuses a group not generated."""
        us = np.asarray(drones, dtype=np.int64)
        acts = np.asarray(actions, dtype=np.int64)
        outside = (us < 0) | (us >= self.drones)
        if outside.any():
            raise ValueError(f"drone {int(us[outside][0])} is not in this book of {self.drones} drones")
        if self.actions is None:
            return (us * N_ACTIONS + acts) * self.per_group
        wrong = acts != self.actions[us]
        if wrong.any():
            i = int(np.flatnonzero(wrong)[0])
            raise ValueError(
                f"drone {int(us[i])} has plans for direction {int(self.actions[us[i]])} only, "
                f"not for direction {int(acts[i])} (this book holds each drone's chosen group)"
            )
        return us * self.per_group

    def index(self, drone: int, action: int, plan: int) -> int:
        return int(self._group_starts([drone], [action])[0]) + plan

    def plan_ones(self, p: int) -> np.ndarray:
        return self.ones[self.offsets[p] : self.offsets[p + 1]]

    def matrix(self, p: int) -> np.ndarray:
        """The plan's dense N×S 0/1 matrix (for tests and figures)."""
        m = np.zeros(self.cells * self.slots, dtype=np.int8)
        m[self.plan_ones(p)] = 1
        return m.reshape(self.cells, self.slots)

    def candidates(self, drone: int, action: int) -> CandidatePlans:
        return self.candidate_groups([action], drones=[drone])[0]

    def candidate_groups(self, actions, drones=None) -> list[CandidatePlans]:
        """The candidates of group actions[i] of drone drones[i] (default: drone i), built in
        one vectorised pass: each plan's ones sorted and padded with N·S."""
        acts = np.asarray(actions, dtype=np.int64)
        us = np.arange(len(acts)) if drones is None else np.asarray(drones, dtype=np.int64)
        L, dim = self.per_group, self.cells * self.slots
        plans = (self._group_starts(us, acts)[:, None] + np.arange(L)[None, :]).ravel()
        starts, lengths = self.offsets[plans], self.offsets[plans + 1] - self.offsets[plans]
        within = np.arange(int(lengths.sum())) - np.repeat(np.cumsum(lengths) - lengths, lengths)
        padded = pad_ragged(self.ones[np.repeat(starts, lengths) + within], lengths, dim)
        cost = self.cost[plans]
        return [
            CandidatePlans(padded=padded[i * L : (i + 1) * L], costs=cost[i * L : (i + 1) * L], dim=dim)
            for i in range(len(acts))
        ]

    @cached_property
    def total(self) -> int:
        return len(self.cost)


class PlanGenerator:
    """Generates groups of L plans per drone (all nine directions, or the chosen one); caches
    the geometry."""

    def __init__(self, cfg: ScenarioConfig, grid: Grid | None = None) -> None:
        self.cfg = cfg
        self.grid = grid or Grid.from_config(cfg)
        self.power = PowerModel.from_config(cfg.energy)
        self.J = cfg.plans.visited_cells
        self.L = cfg.plans.per_group
        self.S = cfg.timeslots
        # Padded search-range table: K[m, a, :size[m, a]] are the cells of K(a) from station m.
        ranges = [[self.grid.search_range(m, a) for a in range(N_ACTIONS)] for m in range(cfg.stations)]
        self.k_size = np.array([[len(r) for r in row] for row in ranges], dtype=np.int64)
        width = int(self.k_size.max())
        self.k_cells = np.zeros((cfg.stations, N_ACTIONS, width), dtype=np.int64)
        for m, row in enumerate(ranges):
            for a, r in enumerate(row):
                self.k_cells[m, a, : len(r)] = r
        self.perms = np.array(list(itertools.permutations(range(self.J))), dtype=np.int64)

    def generate(
        self,
        stations: np.ndarray,
        rng: Rng,
        random_destinations: bool = False,
        actions: Sequence[int] | np.ndarray | None = None,
    ) -> PlanBook:
        """Plans for drones standing at `stations` (one station index per drone).

        `rng` is one Generator all drones draw from, or one Generator per drone: then drone u
        draws only from rng[u], exactly what `generate([stations[u]], [rng[u]], ...,
        actions=[actions[u]])` draws. `actions` (one direction per drone) generates only that
        group of each drone (U·L plans); None generates all nine (U·9·L plans).
        With `random_destinations` (the EPOS baseline, §6.2) every plan lands at a station drawn
        uniformly at random instead of the one nearest its last visited cell.
        """
        stations = np.asarray(stations, dtype=np.int64)
        U, L, J = len(stations), self.L, self.J
        _check_rngs(rng, U)
        acts = _check_actions(actions, U)
        owner = np.repeat(np.arange(U), L * (N_ACTIONS if acts is None else 1))  # drone of each plan
        origin = stations[owner]
        action = np.tile(np.repeat(np.arange(N_ACTIONS), L), U) if acts is None else np.repeat(acts, L)
        M = self.cfg.stations
        dest = _draw(rng, owner, lambda r, n: r.integers(0, M, n)) if random_destinations else None
        visits = np.empty((len(owner), J), dtype=np.int64)
        feasible = np.zeros(len(owner), dtype=bool)
        todo = np.arange(len(owner))
        for _attempt in range(64):  # redraw only infeasible plans; rare on sane maps
            visits[todo] = self._draw_cells(origin[todo], action[todo], rng, owner[todo])
            d = None if dest is None else dest[todo]
            feasible[todo] = self._min_minutes(origin[todo], visits[todo], d) <= self.S
            todo = np.flatnonzero(~feasible)
            if todo.size == 0:
                break
        else:
            a_bad = int(action[todo[0]])
            raise PlanGenerationError(
                f"no feasible plan for direction {a_bad} from station {int(origin[todo[0]])}: "
                f"visiting {J} cells does not fit in S={self.S} minutes with speed "
                f"{self.power.speed_mps} m/s on a {self.grid.rows}×{self.grid.cols} grid of "
                f"{self.grid.cell_m} m cells (use fewer visited cells, smaller cells or longer periods)"
            )
        budget_u = _draw(rng, owner, lambda r, n: r.random(n))
        return self._timeline(origin, visits, dest, budget_u, acts)

    def period_plans(
        self,
        seed: int,
        t: int,
        stations: np.ndarray,
        actions: Sequence[int] | np.ndarray,
        drones: Sequence[int] | np.ndarray | None = None,
        random_destinations: bool = False,
    ) -> PlanBook:
        """The plans of period index t of the episode seeded `seed`: drone drones[i] (default i)
        stands at stations[i] and generates the group of actions[i] only, from its own stream
        `streams.drone_stream(seed, drone, t, PLANS)`. A drone that calls this for itself alone
        gets exactly its rows of the book of the whole swarm."""
        us = range(len(stations)) if drones is None else drones
        if len(us) != len(stations):
            raise ValueError(f"need one drone id per station, got {len(us)} ids for {len(stations)} stations")
        rngs = [drone_stream(seed, int(u), t, PLANS) for u in us]
        return self.generate(stations, rngs, random_destinations, actions=actions)

    # -- steps -------------------------------------------------------------------------------

    def _draw_cells(self, origin: np.ndarray, action: np.ndarray, rng: Rng, owner: np.ndarray) -> np.ndarray:
        """|J| distinct positions in each plan's K(a) (all of K when it is smaller than |J|)."""
        n = self.k_size[origin, action]
        picks = np.empty((len(origin), self.J), dtype=np.int64)
        for k in range(self.J):
            avail = np.maximum(n - k, 1)
            x = np.floor(_draw(rng, owner, lambda r, m: r.random(m)) * avail).astype(np.int64)
            # Shift past the positions already taken, in increasing order: a uniform draw
            # without replacement, vectorised across plans.
            taken = np.sort(picks[:, :k], axis=1)
            for j in range(k):
                x += x >= taken[:, j]
            short = k >= n  # K(a) has fewer cells than |J|: revisit its cells in turn
            x = np.where(short, k % np.maximum(n, 1), x)
            picks[:, k] = x
        return self.k_cells[origin[:, None], action[:, None], picks]

    def _destination(self, visits_last: np.ndarray, dest: np.ndarray | None) -> np.ndarray:
        if dest is None:
            return self.grid.nearest_station[visits_last]
        return np.broadcast_to(dest[:, None], visits_last.shape) if visits_last.ndim == 2 else dest

    def _legs(
        self, origin: np.ndarray, visits: np.ndarray, dest: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Best visiting order: (visits reordered, leg lengths (P, |J|+1) in metres)."""
        g = self.grid
        start = g.station_cells[origin]
        ordered = visits[:, self.perms]  # (P, perms, J)
        first = g.cell_distance[start[:, None], ordered[:, :, 0]]
        between = g.cell_distance[ordered[:, :, :-1], ordered[:, :, 1:]]
        last = ordered[:, :, -1]
        home = g.station_to_cell[self._destination(last, dest), last]
        total = first + between.sum(-1) + home
        best = np.argmin(total, axis=1)  # ties: the first order in lexicographic order
        rows = np.arange(len(visits))
        chosen = ordered[rows, best]
        legs = np.concatenate(
            [first[rows, best][:, None], between[rows, best], home[rows, best][:, None]], axis=1
        )
        return chosen, legs

    def _min_minutes(self, origin: np.ndarray, visits: np.ndarray, dest: np.ndarray | None) -> np.ndarray:
        _, legs = self._legs(origin, visits, dest)
        return self._leg_minutes(legs).sum(1) + self.J

    def _leg_minutes(self, legs: np.ndarray) -> np.ndarray:
        return np.ceil(legs / self.power.speed_mps / 60.0 - 1e-9).astype(np.int64)

    def _timeline(
        self,
        origin: np.ndarray,
        visits: np.ndarray,
        dest: np.ndarray | None,
        budget_u: np.ndarray,
        actions: np.ndarray | None,
    ) -> PlanBook:
        """The plans' timelines; budget_u[p] ∈ [0, 1) places plan p's energy budget between its
        cheapest trip and the most it may spend."""
        pm, S, J = self.power, self.S, self.J
        visits, legs = self._legs(origin, visits, dest)
        leg_min = self._leg_minutes(legs)
        fly_min = leg_min.sum(1)
        flight_s = legs.sum(1) / pm.speed_mps
        usable = (1.0 - self.cfg.plans.reserve) * pm.battery_j

        def joules(airtime_min: np.ndarray) -> np.ndarray:
            return pm.flight_w * flight_s + pm.hover_w * (60.0 * airtime_min - flight_s)

        e_min = joules(fly_min + J)
        e_cap = np.minimum(usable, joules(np.full_like(fly_min, S)))
        if np.any(e_min > e_cap + 1e-6):
            raise PlanGenerationError(
                "a trip that senses each visited cell for one minute already spends more than "
                f"{1 - self.cfg.plans.reserve:.0%} of the battery: lower plans.reserve or "
                "plans.visited_cells, or use smaller cells"
            )
        floor = self.cfg.plans.budget_floor
        # the original rule draws from the cheapest trip; a floor (issue 10's calibration) raises
        # that start to a battery fraction, where the trip and the cap allow
        lo = e_min if floor <= 0 else np.maximum(e_min, np.minimum(floor * pm.battery_j, e_cap))
        budget = lo + budget_u * (e_cap - lo)
        # Largest airtime the budget pays for: hover power fills all non-flying time.
        air = np.floor((budget - pm.flight_w * flight_s + pm.hover_w * flight_s) / (60.0 * pm.hover_w) + 1e-9)
        air = np.clip(air.astype(np.int64), fly_min + J, S)
        sense_total = air - fly_min
        base, extra = np.divmod(sense_total, J)
        sense = base[:, None] + (np.arange(J)[None, :] < extra[:, None])
        cost = joules(air) / pm.battery_j

        # Start minute of each sensing segment: legs and earlier segments before it.
        seg_start = np.cumsum(leg_min[:, :J], axis=1) + np.concatenate(
            [np.zeros((len(sense), 1), dtype=np.int64), np.cumsum(sense[:, :-1], axis=1)], axis=1
        )
        seg_len = sense.ravel()
        seg_first = (visits * S + seg_start).ravel()
        offsets = np.zeros(len(cost) + 1, dtype=np.int64)
        np.cumsum(sense_total, out=offsets[1:])
        seg_offsets = np.repeat(np.cumsum(seg_len) - seg_len, seg_len)
        ones = (np.repeat(seg_first, seg_len) + (np.arange(seg_len.sum()) - seg_offsets)).astype(np.int32)
        dest = self._destination(visits[:, -1], dest)
        return PlanBook(
            drones=len(origin) // (self.L * (N_ACTIONS if actions is None else 1)),
            per_group=self.L,
            cells=self.grid.cells,
            slots=S,
            ones=ones,
            offsets=offsets,
            cost=cost,
            origin=origin,
            dest=dest,
            visits=visits,
            sense_min=sense,
            flight_s=flight_s,
            airtime_min=air,
            actions=actions,
        )


# -- random numbers, shared or per drone -----------------------------------------------------------


def _check_rngs(rng: Rng, drones: int) -> None:
    if isinstance(rng, np.random.Generator):
        return
    if len(rng) != drones or not all(isinstance(r, np.random.Generator) for r in rng):
        raise ValueError(
            f"rng must be one numpy Generator or one per drone ({drones}), got {len(rng)} items"
        )


def _check_actions(actions, drones: int) -> np.ndarray | None:
    if actions is None:
        return None
    acts = np.asarray(actions, dtype=np.int64)
    if acts.shape != (drones,) or acts.min(initial=0) < 0 or acts.max(initial=0) >= N_ACTIONS:
        raise ValueError(f"actions must be one direction in 0..{N_ACTIONS - 1} per drone ({drones}), got {actions!r}")
    return acts


def _draw(rng: Rng, owners: np.ndarray, fn: Callable[[np.random.Generator, int], np.ndarray]) -> np.ndarray:
    """fn(generator, n)'s numbers for the plans whose drones are `owners` (in plan order, so
    sorted): all from the one shared generator, or drone by drone from each drone's own one,
    concatenated. A drone with no plan here draws fn(its generator, 0), which consumes nothing."""
    if isinstance(rng, np.random.Generator):
        return fn(rng, len(owners))
    counts = np.bincount(owners, minlength=len(rng))
    return np.concatenate([fn(r, int(c)) for r, c in zip(rng, counts)])
