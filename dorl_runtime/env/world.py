"""The period-level world: drones, stations, the true V, prediction, target, plans and metrics.

One `World` runs an episode of T consecutive periods of a testbed split. Each period:
every drone generates the plans of its chosen direction group from its station, the drones'
plans are chosen (by a `PlanSelector` within those groups, or handed in whole by a baseline),
then executed against the true V: metrics use V, rewards use the prediction V̂ (drones do not
know the truth), the prediction and the target are updated from what was sensed, and the drones
land at their plans' destination stations and recharge.

Randomness: the episode's start period comes from `np.random.default_rng(seed)`; everything else
from per-drone streams (`env.streams`) keyed by the episode seed and the period index, so a drone
process that knows its id, the seed and the period reproduces its plans and the EPOS run seed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.env.energy import PowerModel
from dorl_runtime.env.grid import N_ACTIONS, Grid
from dorl_runtime.env.metrics import PeriodMetrics, drone_rewards, energy_per_station, period_metrics
from dorl_runtime.env.observation import observation_dim, observations
from dorl_runtime.env.plan_generation import PlanBook, PlanGenerator
from dorl_runtime.env.prediction import Predictor, fit_ols, threshold, update_target
from dorl_runtime.env.selection import PlanSelector, SelectionResult
from dorl_runtime.env.streams import epos_seed

PREDICTION_LAGS = 3


class WorldError(ValueError):
    """The scenario and the testbed do not fit together."""


@dataclass(frozen=True)
class Execution:
    """The plans the drones fly in one period, one row per drone."""

    ones: tuple[np.ndarray, ...]  # flat n·S + s indices per drone
    cost: np.ndarray  # (U,) battery fraction
    dest: np.ndarray  # (U,) destination station
    visits: tuple[np.ndarray, ...]  # visited cells in order, per drone

    @classmethod
    def from_book(cls, book: PlanBook, plan_ids: Sequence[int]) -> "Execution":
        ids = np.asarray(plan_ids, dtype=np.int64)
        return cls(
            ones=tuple(book.plan_ones(int(p)) for p in ids),
            cost=book.cost[ids].copy(),
            dest=book.dest[ids].copy(),
            visits=tuple(book.visits[int(p)].copy() for p in ids),
        )


@dataclass(frozen=True)
class PeriodOutcome:
    period: int  # absolute period index in the testbed
    metrics: PeriodMetrics  # against the true V
    rewards: np.ndarray  # (U,) against V̂
    aggregate: np.ndarray  # (N, S) drones per cell-minute
    energy: np.ndarray  # (U,)
    station_energy_j: np.ndarray  # (M,)
    origin: np.ndarray  # (U,) stations departed from
    dest: np.ndarray  # (U,)
    visits: tuple[np.ndarray, ...]
    actions: np.ndarray | None = None
    selection: dict[str, float] = field(default_factory=dict)


def split_bounds(total: int, train_fraction: float, split: str) -> tuple[int, int]:
    n_train = int(round(total * train_fraction))
    return (0, n_train) if split == "train" else (n_train, total)


class World:
    def __init__(
        self,
        cfg: ScenarioConfig,
        values: np.ndarray,
        selector: PlanSelector | None = None,
        random_destinations: bool = False,
        generate_plans: bool = True,
    ) -> None:
        """generate_plans=False: this world never generates plans (the MAPPO timeslot world
        flies its own trajectories through `execute`); `step` and `plans` refuse."""
        values = np.asarray(values)
        if values.ndim != 3:
            raise WorldError(f"testbed values must be periods × cells × slots, got shape {values.shape}")
        T_all, N, S = values.shape
        if N != cfg.grid.cells or S != cfg.timeslots:
            raise WorldError(
                f"testbed has {N} cells × {S} slots but the scenario asks for "
                f"{cfg.grid.rows}×{cfg.grid.cols} = {cfg.grid.cells} cells × {cfg.timeslots} slots"
            )
        self.cfg = cfg
        self.values = values
        self.grid = Grid.from_config(cfg)
        self.power = PowerModel.from_config(cfg.energy)
        self.generator = PlanGenerator(cfg, self.grid)
        self.selector = selector
        self.random_destinations = random_destinations
        self.generate_plans = generate_plans
        self.book: PlanBook | None = None  # the plans of the last step (for inspection and figures)
        lo, hi = split_bounds(T_all, cfg.train_fraction, "train")
        self.coef = fit_ols(values[lo:hi], PREDICTION_LAGS)
        self.lo, self.hi = split_bounds(T_all, cfg.train_fraction, cfg.split)
        if self.hi - self.lo < cfg.periods:
            raise WorldError(
                f"the {cfg.split} split has {self.hi - self.lo} periods (of {T_all} in the testbed), "
                f"fewer than periods={cfg.periods}"
            )
        self.U, self.M, self.N, self.S = cfg.drones, cfg.stations, N, S
        self.seed = cfg.seed

    # -- episode -----------------------------------------------------------------------------

    def reset(self, seed: int | None = None, start: int | None = None) -> None:
        """Start the episode seeded `seed` (None: the scenario's seed), at period `start` (None:
        drawn from the seed, uniformly over the split)."""
        self.seed = self.cfg.seed if seed is None else int(seed)
        last_start = self.hi - self.cfg.periods
        if start is None:
            start = int(np.random.default_rng(self.seed).integers(self.lo, last_start + 1))
        self.start = int(start)
        if not self.lo <= self.start <= last_start:
            raise WorldError(f"start period {self.start} outside [{self.lo}, {last_start}]")
        self.t = 0
        self.stations = np.arange(self.U, dtype=np.int64) % self.M
        hist_idx = np.maximum(self.start - 1 - np.arange(PREDICTION_LAGS), 0)
        self.predictor = Predictor(self.coef, self.values[hist_idx])
        self.target = np.ones((self.N, self.S), dtype=np.int8)
        self.last_own = np.zeros((self.U, self.N))
        self.last_aggregate = np.zeros(self.N)
        self.battery_left = np.ones(self.U)
        self.book = None

    @property
    def period(self) -> int:
        return self.start + self.t

    @property
    def done(self) -> bool:
        return self.t >= self.cfg.periods

    @property
    def prediction(self) -> np.ndarray:
        return self.predictor.current

    def plans(self, actions: Sequence[int]) -> PlanBook:
        """The plans the drones generate this period when they choose `actions`: drone u the
        group of actions[u] from its station, from its own stream (`PlanGenerator.period_plans`).
        Pure: asking changes nothing, and `step(actions)` flies one plan of this very book."""
        acts = self._check_actions(actions)
        if not self.generate_plans:
            raise WorldError("this world generates no plans (generate_plans=False); fly plans with execute()")
        return self.generator.period_plans(
            self.seed, self.t, self.stations, acts, random_destinations=self.random_destinations
        )

    def step(self, actions: Sequence[int]) -> PeriodOutcome:
        """Each drone flies one plan of its chosen direction group, chosen by the selector with
        the period's EPOS seed (`streams.epos_seed`)."""
        acts = self._check_actions(actions)
        if self.selector is None:
            raise WorldError("this world has no plan selector; pass one, or use execute()")
        if self.done:
            raise WorldError("the episode is over; call reset()")
        book = self.plans(acts)
        cands = book.candidate_groups(acts)
        result: SelectionResult = self.selector.select(
            cands, self.target.ravel().astype(np.float64), seed=epos_seed(self.seed, self.t)
        )
        ids = [book.index(u, int(a), int(l)) for u, (a, l) in enumerate(zip(acts, result.indices))]
        self.book = book
        return self.execute(Execution.from_book(book, ids), actions=acts, selection=dict(result.info))

    def _check_actions(self, actions: Sequence[int]) -> np.ndarray:
        acts = np.asarray(actions, dtype=np.int64)
        if acts.shape != (self.U,) or acts.min(initial=0) < 0 or acts.max(initial=0) >= N_ACTIONS:
            raise ValueError(f"need one direction in 0..{N_ACTIONS - 1} per drone ({self.U}), got {actions!r}")
        return acts

    def execute(
        self, plans: Execution, actions: np.ndarray | None = None, selection: dict | None = None
    ) -> PeriodOutcome:
        if self.done:
            raise WorldError("the episode is over; call reset()")
        V = self.values[self.period].astype(np.float64)
        agg = np.zeros(self.N * self.S, dtype=np.int64)
        own = np.zeros((self.U, self.N))
        for u, idx in enumerate(plans.ones):
            np.add.at(agg, idx, 1)
            np.add.at(own[u], idx // self.S, 1.0)
        agg = agg.reshape(self.N, self.S)
        energy = np.asarray(plans.cost, dtype=np.float64)
        v_hat = self.predictor.current
        metrics = period_metrics(agg, V, energy, self.cfg.reward)
        rewards = drone_rewards(agg, v_hat, energy, self.cfg.reward, plans.ones)
        v_bar = threshold(v_hat, self.U, self.N)
        self.target = update_target(self.target, V, agg, v_bar)
        self.predictor.observe(V, agg)
        outcome = PeriodOutcome(
            period=self.period,
            metrics=metrics,
            rewards=rewards,
            aggregate=agg,
            energy=energy,
            station_energy_j=energy_per_station(plans.dest, energy, self.M, self.power.battery_j),
            origin=self.stations.copy(),
            dest=np.asarray(plans.dest).copy(),
            visits=plans.visits,
            actions=actions,
            selection=selection or {},
        )
        self.stations = np.asarray(plans.dest, dtype=np.int64).copy()
        self.last_own = own
        self.last_aggregate = own.sum(0)
        self.battery_left = 1.0 - energy
        self.t += 1
        return outcome

    # -- observations (SPEC §4) --------------------------------------------------------------

    @property
    def obs_dim(self) -> int:
        return observation_dim(self.M, self.N)

    def observations(self) -> np.ndarray:
        """(U, obs_dim) float32, one row per drone (`env.observation.observations`; a drone
        process computes its own row with the same function)."""
        return observations(self.stations, self.battery_left, self.last_own, self.last_aggregate,
                            self.predictor.current, self.period, self.M, self.S)
