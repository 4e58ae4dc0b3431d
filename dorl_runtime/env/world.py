"""The period-level world: drones, stations, the true V, prediction, target, plans and metrics.

One `World` runs an episode of T consecutive periods of a testbed split. Each period:
plans are generated for every drone from its station, the drones' plans are chosen (by a
`PlanSelector` within each drone's direction group, or handed in whole by a baseline), then
executed against the true V: metrics use V, rewards use the prediction V̂ (drones do not know
the truth), the prediction and the target are updated from what was sensed, and the drones
land at their plans' destination stations and recharge.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.env.energy import PowerModel
from dorl_runtime.env.grid import N_ACTIONS, Grid
from dorl_runtime.env.metrics import PeriodMetrics, drone_rewards, energy_per_station, period_metrics
from dorl_runtime.env.plan_generation import PlanBook, PlanGenerator
from dorl_runtime.env.prediction import Predictor, fit_ols, threshold, update_target
from dorl_runtime.env.selection import PlanSelector, SelectionResult

PERIODS_PER_DAY = 48  # 30-minute periods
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
        """generate_plans=False: no plan book (the MAPPO timeslot world flies its own
        trajectories through `execute`); `step` then needs one and refuses."""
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
        self.book = None
        lo, hi = split_bounds(T_all, cfg.train_fraction, "train")
        self.coef = fit_ols(values[lo:hi], PREDICTION_LAGS)
        self.lo, self.hi = split_bounds(T_all, cfg.train_fraction, cfg.split)
        if self.hi - self.lo < cfg.periods:
            raise WorldError(
                f"the {cfg.split} split has {self.hi - self.lo} periods (of {T_all} in the testbed), "
                f"fewer than periods={cfg.periods}"
            )
        self.U, self.M, self.N, self.S = cfg.drones, cfg.stations, N, S
        self.rng = np.random.default_rng(cfg.seed)

    # -- episode -----------------------------------------------------------------------------

    def reset(self, seed: int | None = None, start: int | None = None) -> None:
        self.rng = np.random.default_rng(self.cfg.seed if seed is None else seed)
        last_start = self.hi - self.cfg.periods
        self.start = int(self.rng.integers(self.lo, last_start + 1)) if start is None else int(start)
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
        self._next_book()

    def _next_book(self) -> None:
        if self.generate_plans:
            self.book = self.generator.generate(self.stations, self.rng, self.random_destinations)

    @property
    def period(self) -> int:
        return self.start + self.t

    @property
    def done(self) -> bool:
        return self.t >= self.cfg.periods

    @property
    def prediction(self) -> np.ndarray:
        return self.predictor.current

    def step(self, actions: Sequence[int]) -> PeriodOutcome:
        """Each drone flies one plan of its chosen direction group, chosen by the selector."""
        acts = np.asarray(actions, dtype=np.int64)
        if acts.shape != (self.U,) or acts.min(initial=0) < 0 or acts.max(initial=0) >= N_ACTIONS:
            raise ValueError(f"need one direction in 0..{N_ACTIONS - 1} per drone ({self.U}), got {actions!r}")
        if self.selector is None or self.book is None:
            raise WorldError("this world has no plan selector or no plans; pass one, or use execute()")
        cands = self.book.candidate_groups(acts)
        result: SelectionResult = self.selector.select(
            cands, self.target.ravel().astype(np.float64), seed=int(self.rng.integers(2**31))
        )
        ids = [self.book.index(u, int(a), int(l)) for u, (a, l) in enumerate(zip(acts, result.indices))]
        return self.execute(Execution.from_book(self.book, ids), actions=acts, selection=dict(result.info))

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
        rewards = drone_rewards(agg, v_hat, energy, self.cfg.reward)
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
        if not self.done:
            self._next_book()
        return outcome

    # -- observations (SPEC §4) --------------------------------------------------------------

    @property
    def obs_dim(self) -> int:
        return self.M + 1 + 3 * self.N + 2

    def observations(self) -> np.ndarray:
        """(U, obs_dim) float32: station one-hot, battery left, own last plan and the others'
        aggregate (per-cell minutes / S), predicted requirement per cell (/ its max), time of day."""
        U, N, S = self.U, self.N, self.S
        onehot = np.zeros((U, self.M))
        onehot[np.arange(U), self.stations] = 1.0
        own = self.last_own / S
        others = (self.last_aggregate[None, :] - self.last_own) / S
        need = self.predictor.current.sum(1)
        need = need / need.max() if need.max() > 0 else need
        phase = 2.0 * np.pi * (self.period % PERIODS_PER_DAY) / PERIODS_PER_DAY
        tod = np.array([np.sin(phase), np.cos(phase)])
        obs = np.concatenate(
            [onehot, self.battery_left[:, None], own, others, np.broadcast_to(need, (U, N)),
             np.broadcast_to(tod, (U, 2))],
            axis=1,
        )
        return obs.astype(np.float32)
