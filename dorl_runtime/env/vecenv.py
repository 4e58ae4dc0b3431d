"""Environments for the trainer: several worlds side by side, stepped in worker processes.

`VecMultiAgentEnv` is all the trainer asks of an environment: E episodes of U agents stepped
together, (E, U, D) observations in, (E, U) actions out, (E, U) rewards back, every episode the
same fixed length (`horizon`). `WorldVecEnv` is that for the period-level DO-RL `World`;
`TimeslotVecEnv` for the minute-by-minute `TimeslotWorld` of the MAPPO baseline.

`WorldVecEnv` steps its worlds in the training process or spreads them over worker processes
(spawned, and this module never imports torch, so a worker neither loads it nor inherits its
threads). Each world is reset from its own episode seed, so which process steps it changes
nothing in the results. A worker builds its worlds' plan selectors itself (selectors need not
pickle): the caller hands in a `SelectorFactory`, which must.

With workers, `WorldVecEnv` also flies whole episodes itself (`start_episodes` /
`finish_episodes`): the caller hands in the policy (an `EpisodePolicy`, e.g. the exported numpy
actor), each worker runs it on its own worlds, drawing each drone's action uniform from the
drone's stream (`streams.action_uniforms`), and sends back the episodes' records in one message.
The policy computes every row independently of the batch (`policy.numpy_policy`), so this is
bit for bit the step-by-step loop of one policy call over all E worlds per step: the trainer no
longer waits on a round trip per period, the workers no longer wait on each other at every
period, and the trainer is free to work while they fly.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.env.episodes import EpisodeResult
from dorl_runtime.env.grid import N_ACTIONS
from dorl_runtime.env.selection import PlanSelector, TimedSelector
from dorl_runtime.env.streams import action_uniforms
from dorl_runtime.env.timeslot import TimeslotWorld
from dorl_runtime.env.world import World


# -- the environment interface -----------------------------------------------------------------


@dataclass
class VecStep:
    obs: np.ndarray  # (E, U, D) float32, observations after the step
    rewards: np.ndarray  # (E, U) float64
    dones: np.ndarray  # (E,) bool: the episode ended with this step
    infos: list[dict[str, Any]] = field(default_factory=list)  # per env; "episode" metrics at the end
    # (E,) or (E, U) bool: the step counted (False: a no-op padded step whose actions were ignored
    # and whose reward is 0, masked out of the PPO losses); None: every step counts
    valid: np.ndarray | None = None


@runtime_checkable
class VecMultiAgentEnv(Protocol):
    num_envs: int  # at most this many episodes at once
    n_agents: int
    obs_dim: int
    n_actions: int
    horizon: int  # steps per episode, the same for all

    def reset(self, seeds: Sequence[int]) -> np.ndarray:
        """Start len(seeds) ≤ num_envs episodes, episode i from seeds[i]; (len(seeds), U, D)."""
        ...

    def step(self, actions: np.ndarray) -> VecStep:
        """actions (E, U) for the E episodes started by the last reset."""
        ...

    def describe(self) -> dict[str, Any]:
        """What the episodes are (scenario, selector, …): stored with checkpoints and policies."""
        ...

    def close(self) -> None: ...


class SelectorFactory(Protocol):
    """Builds a world's plan selector in the process that steps the world (so it must pickle:
    worker processes are spawned). `name` is recorded with checkpoints and policies."""

    name: str

    def __call__(self, cfg: ScenarioConfig) -> PlanSelector: ...


class EpisodePolicy(Protocol):
    """What `WorldVecEnv.start_episodes` flies: a recurrent policy whose rows are computed
    independently of the batch (so a worker's rows are those of one call over all worlds), as
    `policy.numpy_policy.NumpyPolicy`. It must pickle (it travels to the worker processes)."""

    agent_ids: int  # 0, or the swarm size whose one-hot ids the policy expects

    def initial_state(self, batch: int) -> np.ndarray: ...

    def act(self, obs: np.ndarray, state: np.ndarray, rng: Any = None, ids: np.ndarray | None = None,
            uniforms: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


@dataclass
class EpisodeRecord:
    """E whole episodes flown by `WorldVecEnv.finish_episodes`, time-major, env e = seeds[e]."""

    obs: np.ndarray  # (T, E, U, D) float32, the observations each step acted on
    actions: np.ndarray  # (T, E, U) int64
    rewards: np.ndarray  # (T, E, U) float64
    dones: np.ndarray  # (T, E) bool
    infos: list[list[dict[str, Any]]]  # [t][e], as VecStep.infos
    # with record_policy: the policy's state before each step, rounded to float32
    # (T, layers, E·U, hidden), and the probability of each action taken (T, E, U) float64
    states: np.ndarray | None = None
    taken: np.ndarray | None = None


def _fly(worlds: Sequence["_TimedWorld"], policy: EpisodePolicy, seeds: Sequence[int], sample: bool,
         record_policy: bool) -> dict[str, Any]:
    """One episode in each world with `policy` — the collection loop of `coordinator.rollout`,
    for these worlds' rows only; the arrays have these worlds on their env axis."""
    t0 = time.process_time()
    n = len(worlds)
    obs = np.stack([w.reset(s) for w, s in zip(worlds, seeds)]).astype(np.float32)
    U = obs.shape[1]
    horizon = worlds[0].world.cfg.periods
    state = policy.initial_state(n * U)
    ids = np.tile(np.arange(U), n) if policy.agent_ids else None
    rec: dict[str, list] = {k: [] for k in ("obs", "actions", "rewards", "dones", "infos", "states", "taken")}
    t_act = 0.0
    for t in range(horizon):
        a0 = time.process_time()
        if record_policy:
            rec["states"].append(state.astype(np.float32))
        uniforms = action_uniforms(seeds, U, t).reshape(n * U) if sample else None
        actions, probs, state = policy.act(obs.reshape(n * U, -1), state, ids=ids, uniforms=uniforms)
        actions = actions.reshape(n, U)
        if record_policy:
            rec["taken"].append(np.take_along_axis(probs, actions.reshape(-1, 1), -1).reshape(n, U))
        t_act += time.process_time() - a0
        res = [w.step(a) for w, a in zip(worlds, actions)]
        rec["obs"].append(obs)
        rec["actions"].append(actions)
        rec["rewards"].append(np.stack([r[1] for r in res]).astype(np.float64))
        rec["dones"].append(np.array([r[2] for r in res], dtype=bool))
        rec["infos"].append([r[3] for r in res])
        obs = np.stack([r[0] for r in res]).astype(np.float32)
    out: dict[str, Any] = {k: np.stack(rec[k]) for k in ("obs", "actions", "rewards", "dones")}
    out["infos"] = rec["infos"]
    if record_policy:
        out["states"], out["taken"] = np.stack(rec["states"]), np.stack(rec["taken"])
    out["act_s"], out["cpu_s"] = t_act, time.process_time() - t0
    return out


def episode_seed(base: int, index: int) -> int:
    """The seed of training episode `index` of a run seeded `base` (independent streams)."""
    return int(np.random.SeedSequence([base, index]).generate_state(1)[0])


# -- the DO-RL worlds ---------------------------------------------------------------------------


class _TimedWorld:
    """One World, the outcomes of its current episode, and the seconds it spent where."""

    def __init__(self, cfg: ScenarioConfig, values: np.ndarray, selector: SelectorFactory,
                 random_destinations: bool) -> None:
        self.selector = TimedSelector(selector(cfg))
        self.world = World(cfg, values, self.selector, random_destinations=random_destinations)
        self.outcomes: list = []
        self.t_world = 0.0
        self.t_observe = 0.0

    def reset(self, seed: int) -> np.ndarray:
        t0 = time.perf_counter()
        self.world.reset(seed=int(seed))
        self.outcomes = []
        t1 = time.perf_counter()
        obs = self.world.observations()
        self.t_world += t1 - t0
        self.t_observe += time.perf_counter() - t1
        return obs

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool, dict]:
        t0 = time.perf_counter()
        out = self.world.step(actions)
        self.outcomes.append(out)
        t1 = time.perf_counter()
        obs = self.world.observations()
        self.t_observe += time.perf_counter() - t1
        self.t_world += t1 - t0
        info: dict[str, Any] = {}
        if self.world.done:
            info["episode"] = EpisodeResult("do-rl", 0, tuple(self.outcomes)).mean_metrics()
            info["start"] = int(self.world.start)
        return obs, out.rewards, self.world.done, info

    def timings(self) -> dict[str, float]:
        sel = self.selector.seconds
        return {"selection": sel, "world": self.t_world - sel, "observe": self.t_observe}


def _worker_main(conn, cfg_json: str, values: np.ndarray, selector: SelectorFactory, random_destinations: bool,
                 n: int) -> None:
    """A worker process: owns n worlds, answers reset/step/timings until told to close."""
    # Ctrl-C reaches the whole process group; the trainer decides when to stop and closes its
    # workers itself, so a worker must not die mid-rollout from the user's first Ctrl-C
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        cfg = ScenarioConfig.model_validate_json(cfg_json)
        worlds = [_TimedWorld(cfg, values, selector, random_destinations) for _ in range(n)]
        conn.send(("ok", None))
    except Exception:  # report the failure to the parent instead of dying silently
        conn.send(("error", traceback.format_exc()))
        return
    while True:
        try:
            cmd, arg = conn.recv()
        except EOFError:
            return
        try:
            if cmd == "reset":
                conn.send(("ok", [w.reset(seed) for w, seed in zip(worlds, arg)]))
            elif cmd == "step":
                conn.send(("ok", [w.step(a) for w, a in zip(worlds, arg)]))
            elif cmd == "episodes":
                policy, seeds, sample, record_policy = arg
                conn.send(("ok", _fly(worlds[: len(seeds)], policy, seeds, sample, record_policy)))
            elif cmd == "timings":
                conn.send(("ok", [w.timings() for w in worlds]))
            elif cmd == "close":
                conn.send(("ok", None))
                return
        except Exception:
            conn.send(("error", traceback.format_exc()))


class WorkerError(RuntimeError):
    """A world failed inside a worker process; the message carries its traceback."""


class WorldVecEnv:
    """E DO-RL worlds (period-level, SPEC §4) as one `VecMultiAgentEnv`."""

    def __init__(
        self,
        cfg: ScenarioConfig,
        values: np.ndarray,
        n_envs: int,
        selector: SelectorFactory,
        workers: int = 0,
        random_destinations: bool = False,
    ) -> None:
        self.cfg = cfg
        self.selector = selector.name
        probe = World(cfg, values)  # validates scenario against testbed here, with a clear error
        self.num_envs = n_envs
        self.n_agents = cfg.drones
        self.obs_dim = probe.obs_dim
        self.n_actions = N_ACTIONS
        self.horizon = cfg.periods
        self.random_destinations = random_destinations
        self.workers = min(workers, n_envs)
        self._active = 0
        self._procs: list = []
        self._conns: list = []
        self._rpc_s = 0.0
        self._act_s = 0.0  # the workers' seconds in the policy (start_episodes)
        self._flying: tuple[list[int], int, float] | None = None  # (busy workers, E, start time)
        # whole episodes in the workers, no round trip per period (start_episodes); in process the
        # step loop of one policy call over all worlds is as fast
        self.runs_episodes = self.workers > 0
        if self.workers == 0:
            self._slots = [_TimedWorld(cfg, values, selector, random_destinations) for _ in range(n_envs)]
        else:
            ctx = mp.get_context("spawn")
            # slot i lives in worker i % W, so a partial rollout (fewer seeds) still uses all workers
            counts = [len(range(w, n_envs, self.workers)) for w in range(self.workers)]
            for w in range(self.workers):
                parent, child = ctx.Pipe()
                proc = ctx.Process(
                    target=_worker_main,
                    args=(child, cfg.model_dump_json(exclude_computed_fields=True), np.asarray(values), selector,
                          random_destinations, counts[w]),
                    daemon=True,
                )
                proc.start()
                child.close()
                self._procs.append(proc)
                self._conns.append(parent)
            for conn in self._conns:
                self._recv(conn)

    # -- plumbing ---------------------------------------------------------------------------

    def _recv(self, conn):
        proc = self._procs[self._conns.index(conn)]
        # poll instead of a bare recv: a worker that dies (killed, out of memory, a failed
        # spawn) must surface as an error, not hang the trainer forever
        while not conn.poll(1.0):
            if not proc.is_alive():
                raise WorkerError(
                    f"worker process {proc.pid} died (exit code {proc.exitcode}); when a script starts "
                    "training, guard it with `if __name__ == '__main__':` (worker processes are spawned)"
                )
        try:
            status, payload = conn.recv()
        except EOFError:
            raise WorkerError(f"worker process {proc.pid} closed its pipe (exit code {proc.exitcode})") from None
        if status == "error":
            raise WorkerError(f"a world failed in a worker process:\n{payload}")
        return payload

    def _scatter(self, cmd: str, items: Sequence) -> list:
        """Send items[i] to slot i (in its worker); gather the answers in slot order."""
        self._land()
        if self.workers == 0:
            if cmd == "reset":
                return [s.reset(x) for s, x in zip(self._slots, items)]
            return [s.step(x) for s, x in zip(self._slots, items)]
        t = time.perf_counter()
        W = self.workers
        per = [list(items[w::W]) for w in range(W)]
        busy = [w for w in range(W) if per[w]]
        for w in busy:
            self._conns[w].send((cmd, per[w]))
        answers = {w: self._recv(self._conns[w]) for w in busy}
        out = [answers[i % W][i // W] for i in range(len(items))]
        self._rpc_s += time.perf_counter() - t
        return out

    # -- whole episodes in the workers ---------------------------------------------------------

    def start_episodes(self, policy: EpisodePolicy, seeds: Sequence[int], sample: bool = True,
                       record_policy: bool = False) -> None:
        """Start one episode per seed (as `reset(seeds)`) flown by `policy` in the workers: each
        drone samples its action with its own uniform (`streams.action_uniforms`), or takes the
        most likely one when not `sample`. Returns at once; `finish_episodes` gathers them."""
        if not self.runs_episodes:
            raise RuntimeError("start_episodes needs worker processes (workers > 0); step the worlds instead")
        if not 1 <= len(seeds) <= self.num_envs:
            raise ValueError(f"start_episodes needs 1..{self.num_envs} seeds, got {len(seeds)}")
        self._land()
        t = time.perf_counter()
        W = self.workers
        seeds = [int(s) for s in seeds]
        busy = [w for w in range(W) if seeds[w::W]]
        for w in busy:
            self._conns[w].send(("episodes", (policy, seeds[w::W], bool(sample), bool(record_policy))))
        self._active = len(seeds)
        self._flying = (busy, len(seeds), t)

    def finish_episodes(self) -> EpisodeRecord:
        """The episodes started by `start_episodes`, env e the episode of seeds[e]."""
        if self._flying is None:
            raise RuntimeError("finish_episodes without start_episodes")
        busy, E, t = self._flying
        self._flying = None
        parts = {w: self._recv(self._conns[w]) for w in busy}
        self._rpc_s += time.perf_counter() - t
        W = self.workers
        first = parts[busy[0]]
        T = first["obs"].shape[0]

        def merged(key: str, axis: int) -> np.ndarray:
            # slot e lives in worker e % W at its index e // W
            shape = list(first[key].shape)
            shape[axis] = E
            out = np.empty(shape, dtype=first[key].dtype)
            for w in busy:
                index = [slice(None)] * len(shape)
                index[axis] = slice(w, None, W)
                out[tuple(index)] = parts[w][key]
            return out

        states = None
        if "states" in first:
            layers, _, H = first["states"].shape[1:]
            U = first["obs"].shape[2]
            # (T, layers, n·U, H) per worker → env axis apart, merged, back to rows e·U + u
            for w in busy:
                parts[w]["states"] = parts[w]["states"].reshape(T, layers, -1, U, H)
            states = merged("states", 2).reshape(T, layers, E * U, H)
        for w in busy:
            self._act_s += parts[w]["act_s"]
        return EpisodeRecord(
            obs=merged("obs", 1),
            actions=merged("actions", 1),
            rewards=merged("rewards", 1),
            dones=merged("dones", 1),
            infos=[[parts[e % W]["infos"][t][e // W] for e in range(E)] for t in range(T)],
            states=states,
            taken=merged("taken", 1) if "taken" in first else None,
        )

    def _land(self) -> None:
        """Gather and drop episodes still in flight (the trainer stopped before using them), so
        that the next command's answer is its own."""
        if self._flying is not None:
            self.finish_episodes()

    # -- VecMultiAgentEnv ----------------------------------------------------------------------

    def reset(self, seeds: Sequence[int]) -> np.ndarray:
        if not 1 <= len(seeds) <= self.num_envs:
            raise ValueError(f"reset needs 1..{self.num_envs} seeds, got {len(seeds)}")
        self._active = len(seeds)
        return np.stack(self._scatter("reset", [int(s) for s in seeds])).astype(np.float32)

    def step(self, actions: np.ndarray) -> VecStep:
        actions = np.asarray(actions, dtype=np.int64)
        if actions.shape != (self._active, self.n_agents):
            raise ValueError(f"need actions of shape ({self._active}, {self.n_agents}), got {actions.shape}")
        res = self._scatter("step", list(actions))
        return VecStep(
            obs=np.stack([r[0] for r in res]).astype(np.float32),
            rewards=np.stack([r[1] for r in res]).astype(np.float64),
            dones=np.array([r[2] for r in res], dtype=bool),
            infos=[r[3] for r in res],
        )

    def describe(self) -> dict[str, Any]:
        return {
            "env": "do-rl-world",
            "scenario": self.cfg.model_dump(mode="json", exclude_computed_fields=True),
            "selector": self.selector,
            "random_destinations": self.random_destinations,
        }

    def timings(self) -> dict[str, float]:
        """Seconds spent in plan generation/execution ('world'), in selection, in building
        observations (summed over worlds, i.e. CPU time across workers) and, with workers,
        the wall time the trainer waited on them ('workers_wall') and their CPU seconds in the
        policy of `start_episodes` ('policy')."""
        if self.workers == 0:
            rows = [s.timings() for s in self._slots]
        else:
            self._land()
            rows = []
            for conn in self._conns:
                conn.send(("timings", None))
            for conn in self._conns:
                rows.extend(self._recv(conn))
        out = {k: float(sum(r[k] for r in rows)) for k in ("world", "selection", "observe")}
        if self.workers:
            out["workers_wall"] = self._rpc_s
            out["policy"] = self._act_s
        return out

    def close(self) -> None:
        try:  # episodes still in flight: their answer comes before the close's
            self._land()
        except (WorkerError, OSError, EOFError):
            self._flying = None
        for conn in self._conns:
            try:
                conn.send(("close", None))
                conn.recv()
            except (OSError, EOFError, BrokenPipeError):
                pass
            conn.close()
        for proc in self._procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()
        self._procs, self._conns = [], []

    def __enter__(self) -> "WorldVecEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- the MAPPO baseline's timeslot worlds -------------------------------------------------------


class _PaddedTimeslotWorld:
    """One TimeslotWorld padded to S minute-steps per period (a period may end before minute S:
    the rest of its slot is no-op steps, reward 0, flagged invalid)."""

    def __init__(self, cfg: ScenarioConfig, values: np.ndarray) -> None:
        self.world = TimeslotWorld(cfg, values)
        self.S = self.world.S
        self.outcomes: list = []
        self.minute = 0  # minute-steps taken in the current slot of S
        self.padding = False  # the current period ended early; the rest of the slot is no-ops
        self.padded_steps = 0
        self.obs: np.ndarray | None = None

    def reset(self, seed: int) -> np.ndarray:
        self.world.reset(seed=int(seed))
        self.outcomes, self.minute, self.padding, self.padded_steps = [], 0, False, 0
        self.obs = self.world.observations()
        return self.obs

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool, dict[str, Any], bool]:
        """(obs, rewards, done, info, real): real is False for a no-op padded step."""
        U = self.world.U
        rewards = np.zeros(U)
        real = not (self.padding or self.world.done)
        if not real:
            self.padded_steps += 1
        else:
            rewards, out = self.world.step(actions)
            if out is not None:
                self.outcomes.append(out)
                self.padding = True
            if not self.world.done:
                self.obs = self.world.observations()
        self.minute += 1
        if self.minute == self.S:
            if not self.padding and not self.world.done:  # cannot happen: a period ends by minute S
                raise RuntimeError("a timeslot period outlasted its S minutes")
            self.minute, self.padding = 0, False
        info: dict[str, Any] = {}
        done = self.world.done and self.minute == 0
        if done:
            res = EpisodeResult("mappo", 0, tuple(self.outcomes))
            info = {"episode": res.mean_metrics(), "start": int(self.world.world.start),
                    "outcomes": tuple(self.outcomes), "padded_steps": self.padded_steps}
        assert self.obs is not None
        return self.obs, rewards, done, info, real


class TimeslotVecEnv:
    """E timeslot worlds as one `VecMultiAgentEnv`, each episode T·S minute-steps (the MAPPO
    baseline, `coordinator/mappo_trainer.py` explains the padding)."""

    def __init__(self, cfg: ScenarioConfig, values: np.ndarray, n_envs: int) -> None:
        self.cfg = cfg
        self._slots = [_PaddedTimeslotWorld(cfg, values) for _ in range(n_envs)]
        probe = self._slots[0].world
        self.num_envs = n_envs
        self.n_agents = probe.U
        self.obs_dim = probe.obs_dim
        self.n_actions = N_ACTIONS
        self.horizon = cfg.periods * probe.S
        # DO-RL's period observation leads each minute's observation and is constant over a period
        self.obs_static_dims = probe.world.obs_dim
        self._active = 0

    def reset(self, seeds: Sequence[int]) -> np.ndarray:
        if not 1 <= len(seeds) <= self.num_envs:
            raise ValueError(f"reset needs 1..{self.num_envs} seeds, got {len(seeds)}")
        self._active = len(seeds)
        return np.stack([s.reset(x) for s, x in zip(self._slots, seeds)]).astype(np.float32)

    def step(self, actions: np.ndarray) -> VecStep:
        actions = np.asarray(actions, dtype=np.int64)
        if actions.shape != (self._active, self.n_agents):
            raise ValueError(f"need actions of shape ({self._active}, {self.n_agents}), got {actions.shape}")
        res = [s.step(a) for s, a in zip(self._slots, actions)]
        infos = []
        for r in res:  # the trainer logs "episode" metrics; outcomes stay out of its rows
            infos.append({k: v for k, v in r[3].items() if k != "outcomes"})
        self.last_infos = [r[3] for r in res]
        return VecStep(
            obs=np.stack([r[0] for r in res]).astype(np.float32),
            rewards=np.stack([r[1] for r in res]).astype(np.float64),
            dones=np.array([r[2] for r in res], dtype=bool),
            infos=infos,
            valid=np.array([r[4] for r in res], dtype=bool),
        )

    def describe(self) -> dict[str, Any]:
        return {
            "env": "mappo-timeslot",
            "scenario": self.cfg.model_dump(mode="json", exclude_computed_fields=True),
            "padding": "each period padded to S minute-steps (no-op, reward 0)",
        }

    def close(self) -> None:
        pass
