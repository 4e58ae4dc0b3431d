"""A drone's own period logic (SPEC §4–5), sans-I/O: what one drone knows, decides and learns.

A drone holds its private state — station, battery, its last plan, its copy of the policy, its
random streams — and the public state every drone of the swarm computes identically: the
predicted requirement V̂ and the target r. A period, in the order the flight loop
(`agent/flight.py`) drives it:

    decide()                      its direction: the policy (do-rl), a random one (epos), none (greedy)
    candidates(direction)         its own plans of that direction, generated locally
      ... EPOS over the tree picks one plan per drone (goal: the target) ...
    flight(selected)              the plan it flies (greedy: its own greedy plan)
      ... the world answers its sensors with the values of its own cell-minutes ...
    observation_plan(readings)    what it sensed, as one vector to sum over the tree
      ... the observation round: an EPOS run of one plan per drone and one iteration, whose
          global response is the swarm's sum per cell-minute of counts and of values ...
    land(totals)                  its reward; V̂ and the target updated from the sums; it lands

Every number comes from the same functions, in the same order, as in the in-process `World`,
and every random draw from the drone's own streams (`env/streams.py`), so a swarm of these
drones flies exactly the episodes of `dorl evaluate` (tests/test_drone.py checks it against
`run_episode`). Nothing here reads a clock or touches the network.

A drone that comes back mid-episode starts from a period, not from the episode's start:
`rejoin(start, knowledge, station)` takes the swarm's shared state (`SwarmKnowledge`, which
any member exports with `knowledge()`; aggregates only) and the station it landed at last, and
stands where the world has a drone that did not take off (battery full, nothing of its own sensed).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from dorl_runtime.agent.body_fields import array_field, int_field, pack_body, unpack_body
from dorl_runtime.agent.envelope import EnvelopeRejected
from dorl_runtime.agent.world_protocol import EpisodeStart, Flight
from dorl_runtime.config import ScenarioConfig
from dorl_runtime.policy.numpy_policy import NumpyPolicy, sample_actions, softmax
from dorl_runtime.env.baselines import greedy_plan
from dorl_runtime.env.energy import PowerModel
from dorl_runtime.env.grid import Grid
from dorl_runtime.env.metrics import drone_rewards
from dorl_runtime.env.observation import observation_dim, observations
from dorl_runtime.env.plan_generation import PlanBook, PlanGenerator
from dorl_runtime.env.prediction import Predictor, threshold, update_target
from dorl_runtime.env.streams import PLANS, action_uniform, drone_stream, epos_seed, random_direction
from dorl_runtime.epos.plans import PlanSet
from dorl_runtime.epos.problem import EposConfig
from dorl_runtime.epos.selector import EposSelector

FLY_METHODS = ("do-rl", "epos", "greedy")


class DroneError(RuntimeError):
    """The flight loop drove the drone out of order (a bug, not remote input)."""


@dataclass(frozen=True, eq=False)
class Decision:
    """What the drone decided at the start of a period (a transition's first half)."""

    obs: np.ndarray  # (D,) float32
    action: int | None  # None: greedy has no direction
    probs: np.ndarray | None  # the policy's probabilities (do-rl)


KNOWLEDGE_VERSION = 1  # of SwarmKnowledge's body: a joiner refuses another


@dataclass(frozen=True, eq=False)
class SwarmKnowledge:
    """What every member holds identically once period t − 1 has landed: V̂'s history and its
    current value, the target r, and the swarm's last sensed counts per cell. All of it comes from
    the episode's public prior and the observation rounds' sums (aggregates only: no drone's
    battery, station, position or plan), so any member can hand it to a drone that rejoins at t."""

    episode: int
    t: int  # the period the holder is about to fly
    history: np.ndarray  # (K, N, S) float64, newest first
    current: np.ndarray  # (N, S) float64: V̂ for period t
    target: np.ndarray  # (N, S) int8
    last_aggregate: np.ndarray  # (N,) float64

    def to_body(self) -> bytes:
        K, N, S = self.history.shape
        return pack_body({
            "v": KNOWLEDGE_VERSION, "episode": self.episode, "t": self.t, "shape": [K, N, S],
            "history": np.ascontiguousarray(self.history, dtype="<f8").tobytes(),
            "current": np.ascontiguousarray(self.current, dtype="<f8").tobytes(),
            "target": np.ascontiguousarray(self.target, dtype="i1").tobytes(),
            "last_aggregate": np.ascontiguousarray(self.last_aggregate, dtype="<f8").tobytes(),
        })

    @classmethod
    def from_body(cls, body: bytes, shape: tuple[int, int, int]) -> SwarmKnowledge:
        """`shape`: (K, N, S) of the receiver's own scenario; anything else is refused."""
        w = "knowledge"
        obj = unpack_body(body, w)
        if obj.get("v") != KNOWLEDGE_VERSION:
            raise EnvelopeRejected("schema-version", f"{w}.v={obj.get('v')!r:.20} != {KNOWLEDGE_VERSION}")
        if obj.get("shape") != list(shape):
            raise EnvelopeRejected("bad-body", f"{w}.shape={obj.get('shape')!r:.40}, expected {list(shape)}")
        K, N, S = shape
        target = array_field(obj, "target", w, "i1", N * S)
        if not np.isin(target, (0, 1)).all():
            raise EnvelopeRejected("bad-body", f"{w}.target: values other than 0 and 1")
        return cls(int_field(obj, "episode", w), int_field(obj, "t", w),
                   array_field(obj, "history", w, "<f8", K * N * S).reshape(K, N, S),
                   array_field(obj, "current", w, "<f8", N * S).reshape(N, S),
                   target.reshape(N, S), array_field(obj, "last_aggregate", w, "<f8", N))


class DroneBrain:
    def __init__(self, cfg: ScenarioConfig, drone: int, method: str, policy: NumpyPolicy | None = None,
                 sample: bool = False, learning: bool = False) -> None:
        """`learning`: a do-rl drone of a training swarm, which starts without a policy and is
        given each new version between episodes (`install_policy`, agent/learning.py)."""
        if method not in FLY_METHODS:
            raise ValueError(f"method {method!r}: a drone flies one of {', '.join(FLY_METHODS)}")
        if method == "do-rl" and policy is None and not learning:
            raise ValueError("method do-rl needs a policy (or learning=True: the learner sends it one)")
        if not 0 <= drone < cfg.drones:
            raise ValueError(f"drone {drone} is not one of the scenario's {cfg.drones} drones (0..{cfg.drones - 1})")
        self.cfg, self.id, self.method, self.policy, self.sample = cfg, drone, method, policy, sample
        self.grid = Grid.from_config(cfg)
        self.power = PowerModel.from_config(cfg.energy)
        self.generator = PlanGenerator(cfg, self.grid)
        self.selector = EposSelector.from_config(cfg.epos)
        self.M, self.N, self.S, self.U = cfg.stations, cfg.grid.cells, cfg.timeslots, cfg.drones
        if policy is not None:
            policy.check_fits(self.obs_dim, cfg.drones)
        self.episode: EpisodeStart | None = None
        self.t = 0
        self._book: PlanBook | None = None
        self._decision: Decision | None = None
        self._flight: Flight | None = None

    @property
    def obs_dim(self) -> int:
        return observation_dim(self.M, self.N)

    def abandon(self) -> None:
        """Give up the episode under way (the next one starts before it ended): the brain is then
        between episodes, as after its last period."""
        self.episode = None
        self._book = self._decision = self._flight = None

    def install_policy(self, policy: NumpyPolicy) -> None:
        """Fly `policy` from the next episode on; between episodes only, so that one episode is
        flown by one policy (its hidden state starts from that policy's)."""
        if not self.done:
            raise DroneError(f"a new policy mid-episode (period {self.t} of episode {self._started().episode})")
        policy.check_fits(self.obs_dim, self.U)
        self.policy = policy

    # -- episode -----------------------------------------------------------------------------

    def reset(self, start: EpisodeStart) -> None:
        if self.id not in start.drones:
            raise DroneError(f"drone {self.id} does not fly in episode {start.episode}")
        if start.history.shape[1:] != (self.N, self.S):
            raise DroneError(f"episode {start.episode} is for {start.history.shape[1]} cells × "
                             f"{start.history.shape[2]} slots; this drone's scenario has {self.N} × {self.S}")
        self.episode = start
        self.t = 0
        self.station = self.id % self.M
        self.battery_left = 1.0
        self.last_own = np.zeros(self.N)
        self.last_aggregate = np.zeros(self.N)
        self.target = np.ones((self.N, self.S), dtype=np.int8)
        self.predictor = Predictor(start.coef, start.history)
        self.state = self.policy.initial_state(1) if self.policy is not None else None
        self._book = self._decision = self._flight = None

    def knowledge(self) -> SwarmKnowledge:
        """The swarm's shared state as this member holds it between two periods (copies)."""
        start = self._started()
        if self._decision is not None:
            raise DroneError("knowledge() mid-period: it is the state between two periods")
        p = self.predictor
        return SwarmKnowledge(start.episode, self.t, p.history.copy(), p.current.copy(), self.target.copy(),
                              self.last_aggregate.copy())

    def rejoin(self, start: EpisodeStart, known: SwarmKnowledge, station: int) -> None:
        """Fly `start`'s episode from period `known.t` on, with the swarm's shared state and the
        drone's own station (where it landed last: its own record, no message carries it).

        It flew none of the periods just before (it was away), so it stands as the world has it:
        battery full (a drone that does not take off spends nothing) and no cell of its own sensed
        last period. The policy's hidden state starts afresh: what it carried died with the
        process."""
        self.reset(start)
        if known.episode != start.episode or not 0 < known.t < start.periods:
            raise DroneError(f"knowledge of episode {known.episode} period {known.t} to rejoin episode "
                             f"{start.episode} of {start.periods} periods")
        if not 0 <= station < self.M:
            raise DroneError(f"station {station} outside [0, {self.M})")
        self.t = known.t
        self.station = int(station)
        self.target = np.array(known.target, dtype=np.int8)
        self.last_aggregate = np.array(known.last_aggregate, dtype=np.float64)
        self.predictor.history = np.array(known.history, dtype=np.float64)
        self.predictor.current = np.array(known.current, dtype=np.float64)

    @property
    def seed(self) -> int:
        return self._started().seed

    @property
    def period(self) -> int:
        return self._started().start + self.t

    @property
    def done(self) -> bool:
        return self.episode is None or self.t >= self.episode.periods

    def _started(self) -> EpisodeStart:
        if self.episode is None:
            raise DroneError("no episode started")
        return self.episode

    # -- a period ----------------------------------------------------------------------------

    def observation(self) -> np.ndarray:
        return observations(
            np.array([self.station]), np.array([self.battery_left]), self.last_own[None, :],
            self.last_aggregate, self.predictor.current, self.period, self.M, self.S,
        )[0]

    def decide(self) -> Decision:
        self._started()
        if self.done:
            raise DroneError("the episode is over")
        obs = self.observation()
        probs = None
        if self.method == "do-rl":
            if self.policy is None:
                raise DroneError("a learning drone has no policy yet (install_policy before the episode)")
            logits, self.state = self.policy.forward(obs[None, :], self.state, np.array([self.id]))
            probs = softmax(logits)
            if self.sample:
                action = int(sample_actions(probs, np.array([action_uniform(self.seed, self.id, self.t)]))[0])
            else:
                action = int(probs.argmax(-1)[0])
            probs = probs[0]
        elif self.method == "epos":
            action = random_direction(self.seed, self.id, self.t)
        else:
            action = None
        self._decision = Decision(obs, action, probs)
        self._book = self._flight = None
        return self._decision

    def candidates(self) -> PlanSet:
        """This drone's plans of the direction it decided, as the EPOS core takes them."""
        d = self._decided()
        if d.action is None:
            raise DroneError("greedy flies its own plan; it offers no candidates")
        rng = drone_stream(self.seed, self.id, self.t, PLANS)
        self._book = self.generator.generate(
            np.array([self.station]), [rng], random_destinations=self.method == "epos", actions=np.array([d.action]))
        c = self._book.candidates(0, d.action)
        return PlanSet.from_padded(c.padded, c.costs, c.dim)

    def goal(self) -> np.ndarray:
        return self.target.ravel().astype(np.float64)

    def epos_config(self, timeout: float | None = None) -> EposConfig:
        return replace(self.selector.config(epos_seed(self.seed, self.t)), timeout=timeout)

    def flight(self, selected: int | None) -> Flight:
        """The plan this drone flies: plan `selected` of its candidates, or its greedy plan."""
        d = self._decided()
        if d.action is None:
            g = greedy_plan(self.grid, self.power, self.S, self.cfg.plans.reserve, self.predictor.current, self.station,
                            self.cfg.plans.budget_floor)
            ones, cost, dest, visits = g.ones, g.cost, g.dest, g.visits
        else:
            if self._book is None:
                raise DroneError("flight() before candidates()")
            p = self._book.index(0, d.action, int(selected))
            ones, cost, dest, visits = (self._book.plan_ones(p), float(self._book.cost[p]), int(self._book.dest[p]),
                                        self._book.visits[p])
        ep = self._started().episode
        self._flight = Flight(ep, self.t, int(self.station), int(dest), float(cost),
                              np.asarray(ones, dtype=np.int32), np.asarray(visits, dtype=np.int64))
        return self._flight

    def observation_plan(self, values: np.ndarray, joiners=()) -> PlanSet:
        """What this drone sensed as one plan of 2·N·S + U values: 1 per cell-minute it sensed, then
        the value it read there, then a vote (1) for each drone it sees back and ready to join.
        Summed over the tree, it gives counts and value sums per cell-minute, and how many members
        saw each drone back — and no drone's own readings leave it."""
        f = self._flown()
        values = np.asarray(values, dtype=np.float64)
        if values.shape != f.ones.shape:
            raise DroneError(f"{values.size} readings for {f.ones.size} cell-minutes")
        NS = self.N * self.S
        vec = np.zeros((1, 2 * NS + self.U))
        vec[0, f.ones] = 1.0
        vec[0, NS + f.ones] = values
        for j in joiners:
            vec[0, 2 * NS + int(j)] = 1.0
        return PlanSet.from_dense_auto(vec, [0.0])

    def admitted(self, totals: np.ndarray, members) -> set[int]:
        """The drones every one of the round's `members` voted for: the swarm takes them back from
        the next period. Every member computes it from the same sums, so all agree."""
        votes = np.asarray(totals, dtype=np.float64)[2 * self.N * self.S:]
        members = set(members)
        return {j for j in range(min(self.U, votes.size)) if j not in members and votes[j] == len(members)}

    def observation_config(self, timeout: float | None = None) -> EposConfig:
        """The observation round: one iteration of one plan each; the costs are never used."""
        return EposConfig(global_cost="rmse", local_cost="disc", iterations=1, children=self.selector.children,
                          seed=0, timeout=timeout)

    def observation_goal(self) -> np.ndarray:
        return np.zeros(2 * self.N * self.S + self.U)

    def land(self, totals: np.ndarray) -> float:
        """The swarm's sums of the observation round in, the drone's reward out; V̂, the target and
        the drone's own state move on to the next period."""
        f = self._flown()
        totals = np.asarray(totals, dtype=np.float64)
        NS = self.N * self.S
        if totals.shape not in ((2 * NS,), (2 * NS + self.U,)):
            raise DroneError(f"observation totals of {totals.shape} values, expected {2 * NS + self.U}")
        totals = totals[:2 * NS]  # the join votes are the flight loop's (admitted)
        counts = totals[:NS]
        agg = np.rint(counts).astype(np.int64).reshape(self.N, self.S)
        sensed = np.divide(totals[NS:], counts, out=np.zeros(NS), where=counts > 0).reshape(self.N, self.S)
        v_hat = self.predictor.current
        reward = float(drone_rewards(agg, v_hat, np.array([f.cost]), self.cfg.reward, [f.ones], self.U)[0])
        v_bar = threshold(v_hat, self.U, self.N)
        self.target = update_target(self.target, sensed, agg, v_bar)
        self.predictor.observe(sensed, agg)
        own = np.zeros(self.N)
        np.add.at(own, f.ones // self.S, 1.0)
        self.last_own = own
        self.last_aggregate = agg.sum(1).astype(np.float64)
        self.station = f.dest
        self.battery_left = 1.0 - f.cost
        self.t += 1
        self._decision = self._flight = self._book = None
        return reward

    def _decided(self) -> Decision:
        if self._decision is None:
            raise DroneError("no decision for this period yet")
        return self._decision

    def _flown(self) -> Flight:
        if self._flight is None:
            raise DroneError("the drone has not flown this period")
        return self._flight
