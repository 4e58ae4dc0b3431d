"""The learner service over Zenoh: drones' transitions in, versioned weights out.

    dorl/<swarm>/learn/transition/*  in:  a drone's Transition (envelope LEARN from the drone's id)
    dorl/<swarm>/learn/weights       out: Weights version v after update v (envelope LEARN from "learner")
    dorl/<swarm>/learn/latest        queryable: the newest Weights (late joiners, restarted drones)
    dorl/<swarm>/learn/report        out: {"ev": "weights" | "done", version, episode, counts} (REPORT)
    dorl/<swarm>/learn/alive/<incarnation>  liveliness token, declared last
    dorl/<swarm>/world/report        in, with `world_metrics` (a simulation): the world's ground
                                     truth of each episode, logged in train.csv as `dorl train` does

It wraps the in-process trainer (`coordinator.trainer.Trainer`) unchanged: the same
LearnerConfig, run folder, train.csv and eval.csv (its evaluator flies the eval split in
process, as `dorl train`'s does), checkpoint.pt written atomically, policy.npz, and `resume`
from the checkpoint after a crash. Only the rollout comes from elsewhere: the episodes the
swarm flew, assembled from transitions (`assembly.py`) and replayed through the torch networks
(`coordinator.replay`) into the rollout `dorl train` would have collected. Version 0 is the
actor before any update; version v is published after update v (a resumed run starts from the
checkpoint's update count).

`LearnerService` holds no Zenoh object: payloads in, puts out, so its tests drive it in memory.
An update (replay, PPO, logs, evaluation, checkpoint) runs on a worker thread while the loop goes
on taking transitions and answering learn/latest; one update at a time. `run_learner` is the
driver. On SIGTERM it lets a running update finish, checkpoints and leaves.

Restarts. As a service the learner checkpoints at start (version 0, after the untrained policy's
evaluation) and after every update, before that update's weights go out: a learner killed at any
moment and started again on the same run folder (`dorl learner --resume-if-present`) resumes at the
newest version it ever published (or the one it was about to publish), so the drones, which refuse
an older version than the one they hold, accept it — they ignore the same version again. What it
loses is its buffer: the transitions of episodes not yet learned from. A checkpoint costs 14 ms on
the default scenario and network (16 drones, hidden 64: a 1.4 MB checkpoint.pt and a 0.3 MB
policy.npz, written atomically; median of 20 on 2 busy cores) against an update's seconds, so
`dorl train`'s checkpoint_interval only thins them out for in-process runs.

Every report, and a report `{"ev": "received"}` on the tick when transitions came in since the
last one, carries `received`: [[episode, transitions received], ...] for the newest
`RECEIVED_WINDOW` episodes, cumulative, so a report lost in a partition is made good by the next.
The orchestrator compares it with what the drones say they sent: the difference is what was lost
on the way or with a killed learner's buffer (the learner cannot count what it never saw). Once
the run is done it reports on every tick, so the orchestrator can settle that difference on a
report made after the last transition could have come, and `DONE_REPORT_S` after transitions
come in, so that it need not wait for a tick when they all came. After an update, if no
transition comes in for `REPUBLISH_TICKS` ticks, it puts its newest weights (and a report) again: a sync swarm
waits for them, and the first put may have been lost on a cut or lossy link; drones ignore a
version they hold.

Memory is bounded twice: samples waiting for the loop at `INBOX_BYTES` (16 MiB; beyond it they
are dropped and counted "queue-full"), buffered episodes at `buffer_bytes` (64 MiB by default,
`--buffer-mb`; assembly.py). Everything refused or dropped is in every report's counts.
"""

from __future__ import annotations

import asyncio
import signal
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from dorl_runtime.agent.bridges import ByteBudget, query_bridge, sample_bridge
from dorl_runtime.agent.envelope import Envelope, EnvelopeRejected, Kind, open_envelope, pack_map, unpack_map
from dorl_runtime.agent.keys import Keys
from dorl_runtime.agent.learning_protocol import LEARNER_SENDER, Transition, Weights
from dorl_runtime.agent.world_protocol import WORLD_SENDER
from dorl_runtime.agent.zconf import ZenohOptions, open_session
from dorl_runtime.config import ScenarioConfig
from dorl_runtime.coordinator.do_rl_trainer import policy_meta
from dorl_runtime.coordinator.evaluators import PolicyEvaluator
from dorl_runtime.coordinator.learner_config import LearnerConfig
from dorl_runtime.coordinator.replay import replay_rollout
from dorl_runtime.coordinator.trainer import Trainer
from dorl_runtime.env.grid import N_ACTIONS
from dorl_runtime.env.observation import observation_dim
from dorl_runtime.env.vecenv import SelectorFactory, WorldVecEnv
from dorl_runtime.learner.assembly import Batch, EpisodeAssembler, SwarmShape
from dorl_runtime.logs import get_logger

_STOP = object()
TICK_S = 1.0  # how often open episodes are checked for their close timeout
# once the run is done, how soon after a transition comes in its count goes out: the
# orchestrator settles what was lost on it, and waits for nothing else before it stops
DONE_REPORT_S = 0.02
INBOX_BYTES = 16 << 20  # samples waiting for the loop (~20 000 transitions of the default map)
SWARM_SELECTOR = "epos"  # a swarm's drones choose their plans by EPOS over their tree
RECEIVED_WINDOW = 256  # episodes whose received counts each report carries (an episode lasts > TICK_S)
REPUBLISH_TICKS = 5  # ticks without a transition after which the newest weights go out again


class SwarmEpisodes:
    """What the trainer asks of an environment, for episodes a swarm flies: their shape and
    description. The trainer never steps it — `LearnerService` hands it rollouts rebuilt from
    the swarm's transitions (`Trainer.learn`) — so `reset` and `step` refuse.

    `describe()` is that of the `WorldVecEnv` `dorl train` trains on (the training split, plans
    chosen by EPOS), so checkpoints of either resume in the other."""

    def __init__(self, cfg: ScenarioConfig, envs: int) -> None:
        self.cfg = cfg.model_copy(update={"split": "train"})
        self.num_envs = envs
        self.n_agents = cfg.drones
        self.obs_dim = observation_dim(cfg.stations, cfg.grid.cells)
        self.n_actions = N_ACTIONS
        self.horizon = cfg.periods

    def describe(self) -> dict[str, Any]:
        return {"env": "do-rl-world", "scenario": self.cfg.model_dump(mode="json", exclude_computed_fields=True),
                "selector": SWARM_SELECTOR, "random_destinations": False}

    def reset(self, seeds) -> np.ndarray:
        raise RuntimeError("a swarm flies these episodes: the learner replays their transitions (Trainer.learn)")

    def step(self, actions):
        raise RuntimeError("a swarm flies these episodes: the learner replays their transitions (Trainer.learn)")

    def close(self) -> None:
        """Nothing to release: no worlds live here."""


def build_learner_trainer(scenario: ScenarioConfig, learner: LearnerConfig, values: np.ndarray,
                          selector: SelectorFactory, out_dir: str | Path, resume: bool = False,
                          tensorboard: bool = True) -> Trainer:
    """The trainer of `dorl train --method do-rl` on the same run folder, for transitions from a
    swarm: its evaluator flies the eval split in process with `selector` (EPOS, as the swarm)."""
    env = SwarmEpisodes(scenario, learner.envs)
    evaluator = None
    if learner.eval_interval:
        eval_cfg = scenario.model_copy(update={"split": "eval"})
        eval_env = WorldVecEnv(eval_cfg, values, min(learner.eval_episodes, learner.envs), selector, learner.workers)
        evaluator = PolicyEvaluator(eval_env, learner.eval_episodes)
    try:
        make = Trainer.resume if resume else Trainer
        trainer = make(env, learner, out_dir, evaluator, policy_meta(scenario), tensorboard)
    except BaseException:
        if evaluator is not None:
            evaluator.close()
        raise
    trainer.closers.append(evaluator.close if evaluator else (lambda: None))
    return trainer


@dataclass
class Update:
    """What one update did, for the loop to publish."""

    version: int
    episode: int
    payload: bytes  # the weights envelope
    batch: Batch
    seconds: float
    timing: dict[str, float] = field(default_factory=dict)  # seconds by step (learn's), for the report


@dataclass
class LearnerService:
    """The trainer and the transition buffer; payloads in, puts out (no Zenoh, no clock)."""

    trainer: Trainer
    keys: Keys
    incarnation: int
    put: Callable[[str, bytes], None]
    mode: str = "async"
    buffer_bytes: int = 64 << 20
    close_after_s: float = 30.0
    world_metrics: bool = False
    checkpoint_every_update: bool = True  # a restart loses no update (module docstring)
    rejected: Counter = field(default_factory=Counter)  # transitions refused before the buffer
    received: Counter = field(default_factory=Counter)  # episode → transitions that reached us
    _received_reported: bool = True  # no transition came in since the last report
    _quiet_ticks: int = -1  # ticks since an update's publication with no transition since; -1: none pending
    republished: int = 0  # times the newest weights went out again (on_tick)
    latest: bytes = b""  # the newest weights envelope (learn/latest's answer)
    busy: bool = False  # an update is running on its thread
    assemble_s: float = 0.0  # seconds taking transitions in (on the loop) since the last update's report
    # (version, episode) as last published: what reports say. The trainer's own counters move on the
    # update's thread before its weights go out, and a report made meanwhile (a tick, late counts)
    # must not tell the orchestrator of a version nobody can fetch yet, nor end its sync wait early.
    _shown: tuple[int, int] = (0, 0)
    _start: float = field(default_factory=time.perf_counter)

    def __post_init__(self) -> None:
        t = self.trainer
        shape = SwarmShape(t.env.n_agents, t.env.horizon, t.env.obs_dim, t.env.n_actions)
        self.assembler = EpisodeAssembler(shape, self.mode, t.cfg.max_staleness, self.buffer_bytes,
                                          self.close_after_s, self.world_metrics, version=t.update_index,
                                          first_episode=t.episode)
        self.log = get_logger("dorl.learner").bind(swarm=self.keys.swarm)

    @property
    def version(self) -> int:
        return self.trainer.update_index

    @property
    def done(self) -> bool:
        return self.trainer.episode >= self.trainer.cfg.episodes

    def next_size(self) -> int:
        """Episodes in the next update: the trainer's envs, or what is left of the run."""
        cfg = self.trainer.cfg
        return max(1, min(cfg.envs, cfg.episodes - self.trainer.episode))

    # --- start ----------------------------------------------------------------------------------

    def start(self) -> None:
        """run.json, the untrained policy's evaluation, and the current version published."""
        self.trainer.begin()
        if self.checkpoint_every_update and self.trainer.update_index == 0:
            self.trainer.save_checkpoint()  # a restart before the first update resumes, not starts over
        self._shown = (self.version, self.trainer.episode)
        self._publish(self._weights_payload())
        self.report({"ev": "weights", "episodes": [], "acted_with": [], "seconds": 0.0})
        if self.done:
            self.report({"ev": "done"})

    def _weights_payload(self) -> bytes:
        w = Weights.of(self.version, self.trainer.policy())
        return Envelope(self.keys.swarm, Kind.LEARN, LEARNER_SENDER, self.incarnation, self.version, 0, "", -1,
                        w.to_body()).encode()

    # --- inputs ---------------------------------------------------------------------------------

    def on_transition(self, key: str, payload: bytes, now: float) -> None:
        """A sample on learn/transition/<drone>; refused ones are counted, remote input never raises."""
        t0 = time.perf_counter()
        try:
            self._on_transition(key, payload, now)
        finally:
            self.assemble_s += time.perf_counter() - t0

    def _on_transition(self, key: str, payload: bytes, now: float) -> None:
        try:
            env = open_envelope(payload, self.keys.swarm)
            if env.kind is not Kind.LEARN or key != self.keys.learn_transition(env.sender):
                raise EnvelopeRejected("unknown-sender", f"{env.kind.name} from {env.sender[:20]!r} on {key[-40:]}")
            sh = self.assembler.shape
            tr = Transition.from_body(env.body, sh.obs_dim, sh.n_actions)
            self._count_received(tr.episode)
            if self.done:
                raise EnvelopeRejected("run-over", f"episode {tr.episode}: the run has its {self.trainer.cfg.episodes}")
        except EnvelopeRejected as rej:
            self._refused(rej)
            return
        try:
            self.assembler.add(env.sender, tr, now, self.next_size())
        except EnvelopeRejected as rej:  # counted by the assembler
            self._log_refusal(rej, self.assembler.counts[rej.reason])

    def _count_received(self, episode: int) -> None:
        self.received[episode] += 1
        self._received_reported = False
        self._quiet_ticks = -1  # the swarm flies: the weights reached it
        if len(self.received) > 2 * RECEIVED_WINDOW:  # keep the newest window, in amortised O(1)
            for e in sorted(self.received)[:-RECEIVED_WINDOW]:
                del self.received[e]

    def on_tick(self) -> None:
        """The loop's tick: the received counts out, if transitions came in since the last report —
        and, once the run is over, on every tick: the orchestrator settles what was lost on a report
        made after the last transition could have arrived, which a lossy link may delay or drop."""
        if not self._received_reported or self.done:
            self.report({"ev": "received"})
        if self._quiet_ticks < 0 or self.done or self.busy:
            return
        self._quiet_ticks += 1
        if self._quiet_ticks >= REPUBLISH_TICKS:
            # Nothing came in since an update went out: a sync swarm waits for this version, and its
            # put (or its report) may have been lost on a cut or lossy link. Drones ignore the same
            # version; version 0 needs none of this (drones fetch it from learn/latest as they start).
            self._quiet_ticks = 0
            self.republished += 1
            self.put(self.keys.learn_weights, self.latest)
            self.report({"ev": "weights", "episodes": [], "acted_with": [], "seconds": 0.0,
                         "republished": self.republished})

    @property
    def owes_report(self) -> bool:
        """Done, and transitions came in since the last report: `flush_received` is due soon."""
        return self.done and not self.busy and not self._received_reported

    def flush_received(self) -> None:
        """The received counts out, if any came in since the last report."""
        if not self._received_reported:
            self.report({"ev": "received"})

    def on_world_report(self, payload: bytes, now: float | None = None) -> None:
        """A sample on world/report: the ground truth of an episode the swarm flew."""
        try:
            env = open_envelope(payload, self.keys.swarm)
            if env.kind is not Kind.REPORT or env.sender != WORLD_SENDER:
                raise EnvelopeRejected("bad-sender", f"{env.kind.name} from {env.sender[:20]!r} on world/report")
            body = unpack_map(env.body, {"ev": str})
        except EnvelopeRejected as rej:
            self._refused(rej)
            return
        if body["ev"] == "episode":
            self.assembler.on_world_episode(body, now)

    def _refused(self, rej: EnvelopeRejected) -> None:
        self.rejected[rej.reason] += 1
        self._log_refusal(rej, self.rejected[rej.reason])

    def _log_refusal(self, rej: EnvelopeRejected, n: int) -> None:
        if n <= 3 or n % 1000 == 0:  # every reason the first times, then sparsely: no log floods
            self.log.warning("transition refused", reason=rej.reason, detail=rej.detail[:120], count=n)

    # --- updates --------------------------------------------------------------------------------

    def ready_batch(self, now: float) -> Batch | None:
        """The next update's episodes, when they are all in and no update runs."""
        if self.busy or self.done:
            return None
        return self.assembler.take_batch(self.next_size(), now)

    def learn(self, batch: Batch) -> Update:
        """One update on the batch's episodes: replay, PPO, train.csv, evaluation and checkpoint
        when due, the new version's weights. Runs on a worker thread; touches only the trainer."""
        t0 = time.perf_counter()
        tr = self.trainer
        critic = None if tr.learner.critic_after_rollout() else tr.learner.critic
        ro = replay_rollout(tr.learner.actor, critic, batch.obs, batch.actions, batch.rewards, batch.dones,
                            batch.mask, batch.infos)
        before = tr.episode
        t1 = time.perf_counter()
        row = tr.learn(ro, t1 - t0)
        t2 = time.perf_counter()
        saved, evals = tr.timings.get("checkpoint_s"), tr.timings.get("eval_s", 0.0)
        tr.record(row, before, self._start)
        t3 = time.perf_counter()
        evaluated = tr.timings.get("eval_s", 0.0) - evals
        in_record = (tr.timings.get("checkpoint_s") or 0.0) - (saved or 0.0)
        if self.checkpoint_every_update and tr.timings.get("checkpoint_s") == saved:  # record did not save
            tr.save_checkpoint()
        t4 = time.perf_counter()
        payload = self._weights_payload()
        t5 = time.perf_counter()
        # replay: the rollout rebuilt through the torch networks; ppo: the trainer's learn (its
        # critic fill included); record: train.csv and TensorBoard, less the evaluation and the
        # checkpoint it ran when due (counted under theirs)
        timing = {"replay_s": t1 - t0, "ppo_s": t2 - t1, "record_s": t3 - t2 - evaluated - in_record,
                  "eval_s": evaluated, "checkpoint_s": in_record + t4 - t3, "encode_s": t5 - t4}
        return Update(self.version, tr.episode, payload, batch, t5 - t0, timing)

    def published(self, update: Update) -> None:
        """After an update: its weights out, the buffer told the newest version, the report."""
        t0 = time.perf_counter()
        self._shown = (update.version, update.episode)
        self._publish(update.payload)
        self._quiet_ticks = 0
        timing = {**update.timing, "publish_s": time.perf_counter() - t0, "assemble_s": self.assemble_s}
        self.assemble_s = 0.0
        self.assembler.version = update.version
        b = update.batch
        self.log.info("update", version=update.version, episode=update.episode, episodes=list(b.episodes),
                      masked=b.masked, seconds=round(update.seconds, 3),
                      **{k: round(v, 4) for k, v in timing.items()})
        self.report({"ev": "weights", "episodes": list(b.episodes), "acted_with": list(b.versions),
                     "batch_closed_by": list(b.closed_by), "batch_masked": b.masked,
                     "seconds": update.seconds, "timing": timing})
        if self.done:
            self.report({"ev": "done"})

    def _publish(self, payload: bytes) -> None:
        self.latest = payload
        self.put(self.keys.learn_weights, payload)

    def stop(self) -> None:
        """Leaving: a checkpoint of the updates made since the last one (as `dorl train`'s Ctrl-C)."""
        if self.trainer.update_index > 0:
            self.trainer.save_checkpoint()

    # --- reports --------------------------------------------------------------------------------

    def counts(self) -> dict[str, Any]:
        a = self.assembler
        c = a.counts
        drops = ("stale", "episodes-empty", "masked", "did-not-fly")
        refused = Counter(self.rejected)
        refused.update({k: v for k, v in c.items() if k not in drops})
        return {"refused": dict(refused), "stale": c["stale"], "masked": c["masked"],
                "episodes_empty": c["episodes-empty"],
                # which drones the masked steps were, how many the world said were never flown, and
                # why each episode closed (assembly.py): what a dead or cut-off drone cost
                "masked_by_drone": {str(d): n for d, n in sorted(a.masked_by_drone.items())},
                "did_not_fly": c["did-not-fly"], "closed_by": dict(a.closed_by), "republished": self.republished}

    def report(self, body: dict[str, Any]) -> None:
        recent = sorted(self.received.items())[-RECEIVED_WINDOW:]
        version, episode = self._shown
        body = {**body, "version": version, "episode": episode, "updates": version,
                **self.counts(), "received": [list(r) for r in recent]}
        self._received_reported = True
        env = Envelope(self.keys.swarm, Kind.REPORT, LEARNER_SENDER, self.incarnation, version, 0, "", -1,
                       pack_map(body))
        self.put(self.keys.learn_report, env.encode())


# --- the Zenoh driver ---------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class LearnerOptions:
    swarm: str
    zenoh: ZenohOptions
    scenario: ScenarioConfig
    learner: LearnerConfig
    values: np.ndarray  # the testbed's V (the evaluator's eval split)
    selector: SelectorFactory  # the evaluator's plan selector (EPOS, as the swarm's)
    out: Path
    resume: bool = False
    mode: str = "async"
    buffer_bytes: int = 64 << 20
    close_after_s: float = 30.0
    world_metrics: bool = False
    tensorboard: bool = True
    incarnation: int = 0  # 0: from the clock at start, so a restarted learner is always newer


async def run_learner(opts: LearnerOptions) -> int:
    log = get_logger("dorl.learner").bind(swarm=opts.swarm)
    keys = Keys(opts.swarm)
    trainer = build_learner_trainer(opts.scenario, opts.learner, opts.values, opts.selector, opts.out,
                                    opts.resume, opts.tensorboard)
    incarnation = opts.incarnation or time.time_ns() // 1000
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue = asyncio.Queue()
    inbox = ByteBudget(INBOX_BYTES)
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, queue.put_nowait, _STOP)
    try:
        with open_session(opts.zenoh) as session:
            cc = zenoh.CongestionControl.BLOCK

            def put(key: str, payload: bytes) -> None:
                session.put(key, payload, congestion_control=cc)

            service = LearnerService(trainer, keys, incarnation, put, opts.mode, opts.buffer_bytes,
                                     opts.close_after_s, opts.world_metrics)
            declared = []
            try:
                declared.append(session.declare_subscriber(keys.learn_transition_all, sample_bridge(loop, queue, "transition", inbox)))
                if opts.world_metrics:
                    declared.append(session.declare_subscriber(keys.world_report, sample_bridge(loop, queue, "world", inbox)))
                # The queryable before the first publication and its report: whoever hears of a
                # version must find it there (queries wait in the loop's queue until it serves).
                declared.append(session.declare_queryable(keys.learn_latest, query_bridge(loop, queue, "latest")))
                service.start()
                # The token last, once version `service.version` is out: whoever sees us alive can fetch it.
                declared.append(session.liveliness().declare_token(keys.learn_alive(incarnation)))
                log.info("learner up", incarnation=incarnation, mode=opts.mode, version=service.version,
                         episode=trainer.episode, episodes=opts.learner.episodes, out=str(opts.out))
                await _serve(service, keys, queue, inbox, loop, log)
            finally:
                _drop_waiting_queries(queue)
                for d in reversed(declared):
                    try:
                        d.undeclare()
                    except Exception as err:  # the session may already be gone; we are leaving anyway
                        log.debug("undeclare failed", error=str(err))
    finally:
        trainer.close()
    log.info("learner stopped", version=service.version, episode=trainer.episode, **service.counts())
    return 0


async def _serve(service: LearnerService, keys: Keys, queue: asyncio.Queue, inbox: ByteBudget, loop, log) -> None:
    running: asyncio.Future | None = None
    tick = loop.call_later(TICK_S, queue.put_nowait, ("tick", "", b""))
    soon: asyncio.TimerHandle | None = None  # a done run's received counts, DONE_REPORT_S after they change
    try:
        while True:
            item = await queue.get()
            if item is _STOP:
                break
            kind = item[0]
            if kind in ("transition", "world"):
                if dropped := inbox.taken(len(item[2])):
                    service.rejected["queue-full"] += dropped
            try:
                if kind == "transition":
                    service.on_transition(item[1], item[2], time.monotonic())
                elif kind == "world":
                    service.on_world_report(item[2], time.monotonic())
                elif kind == "latest":
                    _answer(service, keys, item[2])
                elif kind == "tick":
                    tick = loop.call_later(TICK_S, queue.put_nowait, ("tick", "", b""))
                    service.on_tick()
                elif kind == "soon":
                    soon = None
                    service.flush_received()
                elif kind == "updated":
                    running = None
                    service.busy = False
                    service.published(item[2].result())
                if soon is None and service.owes_report:  # coalesced: one report for a burst
                    soon = loop.call_later(DONE_REPORT_S, queue.put_nowait, ("soon", "", b""))
                batch = service.ready_batch(time.monotonic())
                if batch is not None:
                    service.busy = True
                    running = asyncio.ensure_future(asyncio.to_thread(service.learn, batch))
                    running.add_done_callback(lambda fut: queue.put_nowait(("updated", "", fut)))
            except Exception:  # our own bug on one item: log it loudly, count it, keep serving
                service.rejected["internal-error"] += 1
                log.exception("internal error while handling an item", kind=kind)
    finally:
        tick.cancel()
        if soon is not None:
            soon.cancel()
        if running is not None:  # let the update finish: it holds the trainer mid-step
            service.trainer.request_stop()
            try:
                service.published(await running)
            except Exception:
                log.exception("the last update failed")
        service.stop()


def _answer(service: LearnerService, keys: Keys, query) -> None:
    """Reply to one learn/latest query with the newest weights, and finalize it."""
    with query:
        try:
            query.reply(keys.learn_latest, service.latest)
        except zenoh.ZError as err:  # the querier is gone (timed out, or left): nothing to answer
            service.rejected["reply-failed"] += 1
            service.log.debug("reply failed", error=str(err))


def _drop_waiting_queries(queue: asyncio.Queue) -> None:
    while not queue.empty():
        item = queue.get_nowait()
        if item is not _STOP and item[0] == "latest":
            item[2].drop()
