"""Transitions in, batches of whole episodes out: the learner's buffer, sans I/O.

`EpisodeAssembler` keeps the transitions of each episode by (period t, drone) until the episode
closes, then hands out batches of closed episodes as the arrays `coordinator.replay` turns into
a rollout. It knows no clock (`now` is passed in), no Zenoh and no torch.

An episode closes when every drone's T periods are accounted for — received, dropped as too
stale, or, by the world's report of the episode, not flown (a drone killed, frozen or held out
of that period sends nothing for it) — and, with `world_metrics`, that report is in
("complete"); or when each drone still missing steps has sent a transition of a later episode (a
drone flies its episodes in order: it moved on, so the missing steps are lost: "moved-on"); or
`world_grace_s` after the world's report and its last transition, with steps the world says were
flown still missing (lost on a link, or a drone killed between its flight and its transition:
"world-grace"); or `close_after_s` after its last transition ("timeout": a drone died and no
world report came). Steps still missing then are masked (`Rollout.mask`), zeros in every array,
and counted, in all and per drone (`masked_by_drone`); the steps the world said were not flown
are counted apart too ("did-not-fly", of the masked ones), and each closed episode's reason
(`closed_by`).

Batches (`take_batch(n, now)`), `n` = the trainer's episodes per update:
  sync   the n lowest-numbered closed episodes, once no lower-numbered episode is still open —
         episode order, as `dorl train` collects them (the orchestrator waits for the new
         weights before it starts the next batch, so every transition acted with the newest).
  async  the n lowest-numbered closed episodes, whatever is still open; a transition acting
         with weights more than `max_staleness` versions older than the learner's is dropped,
         when it arrives and again when its episode is batched (counted as "stale").

Every transition refused or dropped is counted by reason (`counts`). Refused (EnvelopeRejected,
nothing stored): "unknown-sender" (no drone of the swarm, or not the sender of the envelope),
"bad-shape" (an observation of another length), "bad-step" (t outside the episode), "bad-done"
(done set on any period but the last, or not on it), "future-version" (weights the learner never
published), "seed-mismatch" (another seed than the episode's first transition), "duplicate",
"late" (its episode was batched already), "buffer-full" (see below). Dropped on purpose:
"stale". Whole episodes dropped because no step of theirs survived: "episodes-empty".

Memory. An episode buffer takes T·U·(4·D + 18) bytes (104 KB on the default scenario) from the
moment its first transition arrives; the buffers together stay under `max_bytes` (a transition
that would open one more beyond it is refused as "buffer-full"), except that the episodes the next
sync batch needs are always admitted (at most n more), so a flood of made-up episodes cannot
stall a sync run.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dorl_runtime.agent.envelope import EnvelopeRejected
from dorl_runtime.agent.learning_protocol import Transition

MODES = ("sync", "async")


@dataclass(frozen=True)
class SwarmShape:
    drones: int  # U
    periods: int  # T
    obs_dim: int  # D
    n_actions: int = 9

    def episode_bytes(self) -> int:
        return self.periods * self.drones * (4 * self.obs_dim + 8 + 8 + 1 + 1)


@dataclass
class _Episode:
    episode: int
    seed: int
    obs: np.ndarray  # (T, U, D) float32
    actions: np.ndarray  # (T, U) int64
    rewards: np.ndarray  # (T, U) float64
    versions: np.ndarray  # (T, U) int64
    got: np.ndarray  # (T, U) bool: a transition is held
    accounted: np.ndarray  # (T, U) bool: held, or dropped as stale
    last_seen: float
    world: dict[str, Any] | None = None
    absent: np.ndarray | None = None  # (T, U) bool: the world says the drone did not fly the period
    closed_by: str = ""

    def settled(self) -> np.ndarray:
        """(T, U): steps that need nothing more — held, dropped as stale, or not flown."""
        return self.accounted if self.absent is None else self.accounted | self.absent

    def missing_drones(self) -> np.ndarray:
        return np.flatnonzero(~self.settled().all(0))

    def note_world(self, info: dict[str, Any], absent: list[tuple[int, int]], now: float | None) -> None:
        self.world = info
        self.absent = np.zeros_like(self.accounted)
        for t, d in absent:
            self.absent[t, d] = True
        if now is not None:  # the grace runs from the report as from a transition
            self.last_seen = max(self.last_seen, now)


@dataclass(frozen=True, eq=False)
class Batch:
    """Closed episodes, side by side in episode order: the arrays of `replay.replay_rollout`."""

    episodes: tuple[int, ...]
    seeds: tuple[int, ...]
    obs: np.ndarray  # (T, E, U, D) float32
    actions: np.ndarray  # (T, E, U) int64
    rewards: np.ndarray  # (T, E, U) float64
    dones: np.ndarray  # (T, E) bool
    mask: np.ndarray | None  # (T, E, U) float32, None when every step was received
    infos: list[dict[str, Any]]  # per episode: {"episode": world metrics, "start"} when known
    masked: int  # steps masked in this batch
    versions: tuple[int, int]  # oldest and newest weights version the batch acted with
    closed_by: tuple[str, ...] = ()  # per episode: why it closed (module docstring)
    masked_by_drone: dict[int, int] = field(default_factory=dict)  # drone → its steps masked here


@dataclass
class EpisodeAssembler:
    shape: SwarmShape
    mode: str = "async"
    max_staleness: int = 2
    max_bytes: int = 64 << 20
    close_after_s: float = 30.0
    world_metrics: bool = False  # an episode also waits (bounded) for the world's report of it
    world_grace_s: float = 5.0  # after the world's report: how long flown steps may still come in
    version: int = 0  # the newest weights version the learner published
    first_episode: int = 0  # the episodes below it were learned from already (a resumed run)
    counts: Counter = field(default_factory=Counter)
    masked_by_drone: Counter = field(default_factory=Counter)  # drone → steps masked, over all batches
    closed_by: Counter = field(default_factory=Counter)  # why episodes closed → how many
    _open: dict[int, _Episode] = field(default_factory=dict)
    _closed: dict[int, _Episode] = field(default_factory=dict)
    _latest: dict[int, int] = field(default_factory=dict)  # drone → the highest episode it sent
    _batched_below: int = 0  # every episode below this was batched (sync: or is lost)
    _batched: set[int] = field(default_factory=set)  # async: the batched episodes above it
    _world: dict[int, dict[str, Any]] = field(default_factory=dict)  # world reports before their episode

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode {self.mode!r}: choose one of {', '.join(MODES)}")
        if self.max_staleness < 0:
            raise ValueError(f"max_staleness={self.max_staleness}: must be >= 0")
        if not self.close_after_s > 0 or not self.world_grace_s > 0:
            raise ValueError(f"close_after_s={self.close_after_s}, world_grace_s={self.world_grace_s}: "
                             "both must be above 0 seconds")
        self._batched_below = self.first_episode

    # -- inputs ----------------------------------------------------------------------------------

    def add(self, sender: str, tr: Transition, now: float, next_batch: int = 1) -> None:
        """One drone's transition; raises EnvelopeRejected (counted) when it is refused.
        `next_batch`: how many episodes the next update takes (admitted beyond the byte bound)."""
        try:
            self._add(sender, tr, now, next_batch)
        except EnvelopeRejected as rej:
            self.counts[rej.reason] += 1
            raise

    def _add(self, sender: str, tr: Transition, now: float, next_batch: int) -> None:
        sh = self.shape
        if not sender.isdigit() or int(sender) != tr.drone or tr.drone >= sh.drones:
            raise EnvelopeRejected("unknown-sender", f"{sender[:20]!r} sent drone {tr.drone}'s transition")
        if tr.obs.shape != (sh.obs_dim,):
            raise EnvelopeRejected("bad-shape", f"obs of {tr.obs.size} values, expected {sh.obs_dim}")
        if not 0 <= tr.t < sh.periods:
            raise EnvelopeRejected("bad-step", f"t={tr.t} outside 0..{sh.periods - 1}")
        if tr.done != (tr.t == sh.periods - 1):
            raise EnvelopeRejected("bad-done", f"done={tr.done} at t={tr.t} of {sh.periods}")
        if tr.version > self.version:
            raise EnvelopeRejected("future-version", f"version {tr.version}, newest published {self.version}")
        if self._was_batched(tr.episode):
            raise EnvelopeRejected("late", f"episode {tr.episode} was batched already")
        ep = self._open.get(tr.episode)
        if ep is None:
            if tr.episode in self._closed:
                raise EnvelopeRejected("late", f"episode {tr.episode} closed already")
            ep = self._new_episode(tr, now, next_batch)
        if tr.seed != ep.seed:
            raise EnvelopeRejected("seed-mismatch", f"seed {tr.seed} in episode {tr.episode} of seed {ep.seed}")
        if ep.accounted[tr.t, tr.drone]:
            raise EnvelopeRejected("duplicate", f"episode {tr.episode} t={tr.t} drone {tr.drone}")
        self._latest[tr.drone] = max(self._latest.get(tr.drone, -1), tr.episode)
        ep.last_seen = now
        ep.accounted[tr.t, tr.drone] = True
        if self._stale(tr.version):
            self.counts["stale"] += 1
            return
        ep.obs[tr.t, tr.drone] = tr.obs
        ep.actions[tr.t, tr.drone] = tr.action
        ep.rewards[tr.t, tr.drone] = tr.reward
        ep.versions[tr.t, tr.drone] = tr.version
        ep.got[tr.t, tr.drone] = True

    def _new_episode(self, tr: Transition, now: float, next_batch: int) -> _Episode:
        sh = self.shape
        needed = self.mode == "sync" and tr.episode < self._batched_below + next_batch
        if not needed and self.buffered_bytes() + sh.episode_bytes() > self.max_bytes:
            raise EnvelopeRejected("buffer-full", f"episode {tr.episode}: {self.buffered_bytes()} bytes buffered")
        T, U, D = sh.periods, sh.drones, sh.obs_dim
        ep = _Episode(
            tr.episode, tr.seed, np.zeros((T, U, D), dtype=np.float32), np.zeros((T, U), dtype=np.int64),
            np.zeros((T, U)), np.zeros((T, U), dtype=np.int64), np.zeros((T, U), dtype=bool),
            np.zeros((T, U), dtype=bool), now,
        )
        early = self._world.pop(tr.episode, None)
        if early is not None:
            ep.note_world(*early, now)
        self._open[tr.episode] = ep
        return ep

    def on_world_episode(self, report: dict[str, Any], now: float | None = None) -> None:
        """The world's ground truth of an episode (`ev: episode` on world/report): the metrics and
        start period the trainer logs for it, as `dorl train` logs its worlds', and who did not fly
        which period (`missing`: {"t": [drone, ...]}), whose steps are then not waited for."""
        episode, metrics = report.get("episode"), report.get("metrics")
        if type(episode) is not int or not isinstance(metrics, dict) or self._was_batched(episode):
            return
        info = {"episode": metrics, "start": report.get("start")}
        absent = self._absent(report.get("missing"))
        ep = self._open.get(episode) or self._closed.get(episode)
        if ep is not None:
            ep.note_world(info, absent, now)
        elif len(self._world) < 1024:  # reports of episodes no transition has reached yet
            self._world[episode] = (info, absent)

    def _absent(self, missing: Any) -> list[tuple[int, int]]:
        """The (t, drone) steps of the world's `missing`, those in range (the world is trusted, but
        its report crossed a network: nothing in it may index out of the arrays)."""
        sh, out = self.shape, []
        if not isinstance(missing, dict):
            return out
        for t, drones in missing.items():
            if not (isinstance(t, str) and t.isdigit() and int(t) < sh.periods and isinstance(drones, list)):
                continue
            out.extend((int(t), d) for d in drones if type(d) is int and 0 <= d < sh.drones)
        return sorted(set(out))

    # -- closing and batching --------------------------------------------------------------------

    def _stale(self, version: int) -> bool:
        return self.mode == "async" and version < self.version - self.max_staleness

    def _was_batched(self, episode: int) -> bool:
        return episode < self._batched_below or episode in self._batched

    def buffered_bytes(self) -> int:
        return (len(self._open) + len(self._closed)) * self.shape.episode_bytes()

    def close_due(self, now: float) -> list[int]:
        """Close the open episodes that are due (module docstring); the episodes closed."""
        out = []
        for e, ep in sorted(self._open.items()):
            settled = ep.settled().all()
            moved_on = not settled and all(self._latest.get(int(d), -1) > e for d in ep.missing_drones())
            quiet = now - ep.last_seen
            if settled and (ep.world is not None or not self.world_metrics):
                ep.closed_by = "complete"
            elif moved_on:
                ep.closed_by = "moved-on"
            elif ep.world is not None and quiet >= self.world_grace_s:
                ep.closed_by = "world-grace"
            elif quiet >= self.close_after_s:
                ep.closed_by = "timeout"
            else:
                continue
            out.append(e)
        for e in out:
            self._closed[e] = self._open.pop(e)
            self.closed_by[self._closed[e].closed_by] += 1
        return out

    def take_batch(self, n: int, now: float) -> Batch | None:
        """The next batch of n closed episodes, or None while there is none (module docstring)."""
        if n < 1:
            raise ValueError(f"a batch of {n} episodes")
        self.close_due(now)
        ready = sorted(self._closed)
        if self.mode == "sync" and self._open:
            ready = [e for e in ready if e < min(self._open)]
        for e in ready:
            ep = self._closed[e]
            if self.mode == "async":  # the weights may have moved on while the episode filled
                stale = ep.got & (ep.versions < self.version - self.max_staleness)
                self.counts["stale"] += int(stale.sum())
                ep.got &= ~stale
            if not ep.got.any():  # nothing of it left to learn from
                del self._closed[e]
                self.counts["episodes-empty"] += 1
                self._mark_batched(e)
        ready = [e for e in ready if e in self._closed]
        if len(ready) < n:
            return None
        chosen = [self._closed.pop(e) for e in ready[:n]]
        for ep in chosen:
            self._mark_batched(ep.episode)
        return self._batch(chosen)

    def _mark_batched(self, episode: int) -> None:
        if self.mode == "sync":  # in episode order: whatever lies below was batched or is lost
            self._batched_below = max(self._batched_below, episode + 1)
            return
        self._batched.add(episode)
        while self._batched_below in self._batched:  # keep the set to the episodes above the watermark
            self._batched.discard(self._batched_below)
            self._batched_below += 1

    def _batch(self, eps: list[_Episode]) -> Batch:
        sh = self.shape
        T, E = sh.periods, len(eps)
        got = np.stack([ep.got for ep in eps], axis=1)  # (T, E, U)
        masked = int((~got).sum())
        self.counts["masked"] += masked
        by_drone = {int(d): int(n) for d, n in enumerate((~got).sum(axis=(0, 1))) if n}
        self.masked_by_drone.update(by_drone)
        self.counts["did-not-fly"] += sum(int((ep.absent & ~ep.got).sum()) for ep in eps if ep.absent is not None)
        dones = np.zeros((T, E), dtype=bool)
        dones[-1] = True
        versions = np.concatenate([ep.versions[ep.got] for ep in eps])
        return Batch(
            episodes=tuple(ep.episode for ep in eps), seeds=tuple(ep.seed for ep in eps),
            obs=np.stack([ep.obs for ep in eps], axis=1), actions=np.stack([ep.actions for ep in eps], axis=1),
            rewards=np.stack([ep.rewards for ep in eps], axis=1), dones=dones,
            mask=None if masked == 0 else got.astype(np.float32),
            infos=[dict(ep.world) if ep.world is not None else {} for ep in eps], masked=masked,
            versions=(int(versions.min()), int(versions.max())),
            closed_by=tuple(ep.closed_by for ep in eps), masked_by_drone=by_drone,
        )
