"""A learning drone's side of the learner protocol (agent/learning_protocol.py): weights in,
transitions out. Sans-I/O: payloads in, `put` out; the process driver (agent/process.py) does the
Zenoh part and the flight loop (agent/flight.py) calls the two hooks.

    dorl agent --method do-rl --train ...

needs no policy file: at start the process fetches the learner's newest weights from
learn/latest (a bounded wait, `AgentOptions.weights_timeout_s`) and subscribes to learn/weights.
The drone acts with the newest version it holds, sampling its action from its own stream
(`DroneBrain(sample=True)`), and swaps policies between episodes only: weights that arrive
mid-episode wait for the next episode's start (`on_episode`); weights that arrive between
episodes are installed at once, which is what lets a sync orchestrator wait for every drone to
hold the new version before it starts the next episode. Each install is reported
(`{"ev": "weights", "version"}`).

After every period the drone puts its `Transition` on learn/transition/<id> (`on_period`).
Messages and payload bytes are counted in the episode's report as kinds `transitions` (sent)
and `weights` (received, fetched ones included); weights that arrive between episodes count for
the next one, the episode that flies them.

Weights that are not a well-formed, digest-true message from the learner, or are older than
the version held, are refused with a counted reason (`AgentRuntime.reject`); the same version
again (a fetch and a put crossing) is ignored.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from dorl_runtime.agent.envelope import Envelope, EnvelopeRejected, Kind, open_envelope
from dorl_runtime.agent.learning_protocol import LEARNER_SENDER, MAX_WEIGHTS_PAYLOAD, Transition, Weights

if TYPE_CHECKING:  # the brain brings the scenario's pydantic and the world model
    from dorl_runtime.agent.drone import Decision, DroneBrain
    from dorl_runtime.agent.flight import EpisodeLog
    from dorl_runtime.agent.runtime import AgentRuntime
    from dorl_runtime.agent.world_protocol import EpisodeStart


class LearningError(RuntimeError):
    """A learning drone cannot fly: no weights from the learner within the bound."""


class DroneLearning:
    def __init__(self, brain: DroneBrain, rt: AgentRuntime, put: Callable[[str, bytes], None]) -> None:
        if brain.method != "do-rl" or not brain.sample:
            raise ValueError("a learning drone flies do-rl and samples its actions (DroneBrain(sample=True))")
        self.brain, self.rt, self._put = brain, rt, put
        self.held: Weights | None = None  # the version the brain flies
        self._pending: Weights | None = None  # a newer one, for the next episode
        self._log: EpisodeLog | None = None
        self._carry = [0, 0]  # weights received between episodes: counted in the next one
        self._weights_s = 0.0  # seconds opening, checking and installing weights, for the next episode's timing

    @property
    def version(self) -> int:
        return self.held.version if self.held is not None else -1

    @property
    def newest(self) -> int:
        return max(self.version, self._pending.version if self._pending is not None else -1)

    # -- weights in --------------------------------------------------------------------------------

    def on_weights_payload(self, payload: bytes) -> bool:
        """A put on learn/weights or the reply to a get on learn/latest; whether it was newer
        than what the drone holds (and so kept). Refusals are counted, never raised."""
        t0 = time.perf_counter()
        try:
            return self._on_weights(payload)
        finally:
            self._weights_s += time.perf_counter() - t0

    def _on_weights(self, payload: bytes) -> bool:
        self._count_weights(len(payload))
        try:
            env = open_envelope(payload, self.rt.keys.swarm, MAX_WEIGHTS_PAYLOAD)
            if env.kind is not Kind.LEARN or env.sender != LEARNER_SENDER:
                raise EnvelopeRejected("bad-sender", f"{env.kind.name} from {env.sender[:20]!r} on learn/weights")
            got = Weights.from_body(env.body)
            newest = self._pending if self._pending is not None else self.held
            if newest is not None and got.version == newest.version and got.digest == newest.digest:
                return False  # the same version again: a fetch and a put crossed
            if got.version <= self.newest:
                raise EnvelopeRejected("stale-version", f"weights version {got.version}, {self.newest} held")
            policy = got.policy()
            policy.check_fits(self.brain.obs_dim, self.brain.U)
        except EnvelopeRejected as rej:
            self.rt.reject(rej.reason, rej.detail)
            return False
        except ValueError as err:  # PolicyFileError: a network for another scenario
            self.rt.reject("bad-shape", str(err))
            return False
        self._pending = got
        if self.brain.done:  # between episodes: fly it from the next one on
            self._install()
        return True

    def _count_weights(self, nbytes: int) -> None:
        between = self._log is None or self.brain.done
        row = self._carry if between else self._log.comm["weights"]
        row[0] += 1
        row[1] += nbytes

    def _install(self) -> None:
        w, self._pending = self._pending, None
        self.brain.install_policy(w.policy())
        self.held = w
        self.rt.report({"ev": "weights", "version": w.version})

    # -- the flight loop's hooks ---------------------------------------------------------------------

    def on_episode(self, start: EpisodeStart, log: EpisodeLog) -> None:
        """An episode starts: the newest weights held are the ones it flies."""
        if not self.brain.done:  # the last episode was cut short (a flight error): it is over now
            self.brain.abandon()
        if self._pending is not None:
            t0 = time.perf_counter()
            self._install()
            self._weights_s += time.perf_counter() - t0
        if self.held is None:
            raise LearningError(f"episode {start.episode}: no weights from the learner yet")
        self._log = log
        row = log.comm["weights"]
        row[0] += self._carry[0]
        row[1] += self._carry[1]
        self._carry = [0, 0]
        log.timing["weights"], self._weights_s = self._weights_s, 0.0

    def on_period(self, decision: Decision, reward: float, last: bool) -> None:
        """The period just landed: its transition, to the learner."""
        brain, rt = self.brain, self.rt
        t = brain.t - 1
        tr = Transition(brain.episode.episode, brain.seed, t, brain.id, self.version, decision.obs,
                        int(decision.action), float(reward), bool(last))
        payload = Envelope(rt.keys.swarm, Kind.LEARN, rt.name, rt.incarnation, tr.episode, 0, "", t,
                           tr.to_body()).encode()
        self._put(rt.keys.learn_transition(rt.name), payload)
        if self._log is not None:
            self._log.count("transitions", 1, len(payload))
