"""The training loop: rollouts, PPO updates, evaluation, CSV/TensorBoard logs, checkpoints.

One iteration = one rollout of `envs` episodes + one PPO update. The update takes any rollout
(`Trainer.learn`): the learner service (dorl_runtime/learner/) hands it one rebuilt from a
swarm's transitions and logs and checkpoints it with `begin` and `record`, as `train` does.
Everything random is derived from (seed, iteration) — episode starts from (seed, episode
index), action sampling and minibatch order from (seed, update index) — so the state worth
saving is just the networks, the optimisers, the value normaliser and two counters. A checkpoint holds exactly that, and
`Trainer.resume` continues bit for bit as if the run had never stopped (tested).

Files in the run folder:
  checkpoint.pt   resumable state (torch), replaced atomically every checkpoint_interval episodes
  policy.npz      the actor as plain arrays + metadata (what a drone runs), written with it
  train.csv       one row per update: episode, reward, training metrics, losses, timings
  eval.csv        one row per evaluation: every metric's mean and std on the evaluation split
  run.json        the learner configuration and the environment description
  tb/             TensorBoard events (when tensorboard is installed)
"""

from __future__ import annotations

import csv
import json
import pickle
import time
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dorl_runtime.atomic import atomic_write
from dorl_runtime.coordinator.learner import PPOLearner
from dorl_runtime.coordinator.learner_config import CHECKPOINT_FILE, LearnerConfig
from dorl_runtime.policy.numpy_policy import NumpyPolicy
from dorl_runtime.coordinator.policy import export_policy
from dorl_runtime.coordinator.rollout import PendingRollout, Rollout, collect, finish_collect, start_collect
from dorl_runtime.env.metrics import METRIC_NAMES
from dorl_runtime.env.vecenv import VecMultiAgentEnv, episode_seed
from dorl_runtime.logs import get_logger

CHECKPOINT_FORMAT = "dorl-train-checkpoint"
CHECKPOINT_VERSION = 1
POLICY_FILE = "policy.npz"

# Fields that change how a run is watched or how fast it goes, never what it learns: a resume
# may change them. Everything else must match the checkpoint.
RESUMABLE_CHANGES = frozenset({"episodes", "workers", "eval_interval", "eval_episodes", "checkpoint_interval",
                               "update_threads"})

STAT_COLUMNS = (
    "policy_loss", "value_loss", "entropy", "approx_kl", "clip_frac",
    "actor_grad_norm", "critic_grad_norm", "value_norm_mean", "value_norm_std",
)
TIMING_COLUMNS = ("rollout_s", "update_s", "wall_s")
TRAIN_COLUMNS = ("episode", "update", "reward", *METRIC_NAMES, *STAT_COLUMNS, *TIMING_COLUMNS)
EVAL_COLUMNS = ("episode", "update", *(f"{m}_{s}" for m in METRIC_NAMES for s in ("mean", "std")))

Evaluator = Callable[[NumpyPolicy], dict[str, dict[str, float]]]


class CheckpointError(ValueError):
    """A checkpoint is missing, damaged or belongs to a different run; the message says which."""


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read and check a training checkpoint; every problem is a CheckpointError naming the file."""
    p = Path(path)
    if p.is_dir():
        p = p / CHECKPOINT_FILE
    if not p.is_file():
        raise CheckpointError(f"{p}: no checkpoint there (train without --resume first, or point at the run folder)")
    try:
        state = torch.load(p, map_location="cpu", weights_only=True)
    except (RuntimeError, OSError, EOFError, zipfile.BadZipFile, ValueError, pickle.UnpicklingError) as err:
        raise CheckpointError(f"{p}: not a readable training checkpoint ({str(err).splitlines()[0]})") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{p}: not a dorl training checkpoint (a policy .npz is loaded with --checkpoint instead)")
    if state.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{p}: checkpoint version {state.get('version')!r}, this runtime reads {CHECKPOINT_VERSION}")
    for key in ("episode", "update", "learner_config", "env", "learner"):
        if key not in state:
            raise CheckpointError(f"{p}: damaged checkpoint, no {key!r}")
    return state


def convergence_episode(episodes, rewards, window: int = 250, tol: float = 0.05) -> int | None:
    """The first episode at which the smoothed reward comes within tol·rise of its final level.

    Smoothed = mean over the last `window` episodes; final level = the smoothed curve's mean over
    the last 20 % of the run (one end point would be as noisy as the rewards); rise = final − the
    smoothed value after the first window. None when the curve never rose. A first crossing, not
    "stays within": the rewards of one update vary with the episodes' start periods far more than
    the policy changes once it has converged.
    """
    episodes, rewards = np.asarray(episodes), np.asarray(rewards, dtype=np.float64)
    if len(rewards) < 5:
        return None
    k = max(1, int(np.searchsorted(episodes, episodes[0] + window)))
    smooth = np.array([rewards[max(0, i - k + 1) : i + 1].mean() for i in range(len(rewards))])
    first = smooth[min(k, len(smooth) - 1)]
    final = smooth[int(0.8 * len(smooth)) :].mean()
    rise = final - first
    if rise <= 0:
        return None
    return int(episodes[int(np.flatnonzero(smooth >= final - tol * rise)[0])])


class Trainer:
    def __init__(
        self,
        env: VecMultiAgentEnv,
        cfg: LearnerConfig,
        out_dir: str | Path | None = None,
        evaluator: Evaluator | None = None,
        meta: dict[str, Any] | None = None,
        tensorboard: bool = True,
    ) -> None:
        torch.set_num_threads(cfg.torch_threads)
        self.env, self.cfg, self.evaluator = env, cfg, evaluator
        self.out = Path(out_dir) if out_dir is not None else None
        self.meta = dict(meta or {})
        self.learner = PPOLearner(cfg, env.obs_dim, env.n_agents, env.n_actions,
                                  int(getattr(env, "obs_static_dims", 0)))
        self.episode = 0
        self.update_index = 0
        self.timings: dict[str, float] = {}
        self.log = get_logger("trainer")
        self._stop = False
        self._tensorboard = tensorboard
        self._tb = None
        self._last_eval_episode: int | None = None
        self.closers: list[Callable[[], None]] = []  # extra resources to release with the trainer
        self._prefetched: tuple[tuple[int, int], Any, float] | None = None  # the next update's rollout

    # -- resume ----------------------------------------------------------------------------------

    @classmethod
    def resume(
        cls,
        env: VecMultiAgentEnv,
        cfg: LearnerConfig,
        out_dir: str | Path,
        evaluator: Evaluator | None = None,
        meta: dict[str, Any] | None = None,
        tensorboard: bool = True,
    ) -> "Trainer":
        out = Path(out_dir)
        state = load_checkpoint(out)
        saved = state["learner_config"]
        now = cfg.model_dump()
        # a field the checkpoint predates counts as its default, so new options keep old runs resumable
        saved = {k: saved.get(k, LearnerConfig.model_fields[k].default) for k in now}
        diff = sorted(k for k in now if k not in RESUMABLE_CHANGES and saved[k] != now[k])
        if diff:
            listed = ", ".join(f"{k}: checkpoint {saved.get(k)!r}, now {now[k]!r}" for k in diff)
            raise CheckpointError(f"{out / CHECKPOINT_FILE}: the run was trained with other settings ({listed}); "
                                  "resume with the same settings or start a new --out folder")
        if state["env"] != env.describe():
            keys = sorted(k for k in set(state["env"]) | set(env.describe()) if state["env"].get(k) != env.describe().get(k))
            raise CheckpointError(f"{out / CHECKPOINT_FILE}: the checkpoint was trained on a different environment "
                                  f"(differs in {', '.join(keys)}); resume with the same scenario and selector")
        if state["episode"] > cfg.episodes:
            raise CheckpointError(f"{out / CHECKPOINT_FILE}: the run is already at episode {state['episode']}, "
                                  f"beyond --episodes {cfg.episodes}")
        t = cls(env, cfg, out, evaluator, meta, tensorboard)
        try:
            t.learner.load_state_dict(state["learner"])
        except (KeyError, RuntimeError, ValueError) as err:
            raise CheckpointError(f"{out / CHECKPOINT_FILE}: damaged network state ({str(err).splitlines()[0]})") from None
        t.episode, t.update_index = int(state["episode"]), int(state["update"])
        t._last_eval_episode = state.get("last_eval_episode")
        t._truncate_logs()
        return t

    def _truncate_logs(self) -> None:
        """Drop log rows written after the checkpoint (the run died between checkpoints)."""
        assert self.out is not None
        for name in ("train.csv", "eval.csv"):
            p = self.out / name
            if not p.exists():
                continue
            with p.open(newline="") as f:
                rows = list(csv.DictReader(f))
            kept = [r for r in rows if int(r["episode"]) <= self.episode]
            cols = TRAIN_COLUMNS if name == "train.csv" else EVAL_COLUMNS
            with p.open("w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=cols)
                w.writeheader()
                w.writerows(kept)

    # -- the policy ------------------------------------------------------------------------------

    def policy(self) -> NumpyPolicy:
        info = {
            **self.meta,
            "env": self.env.describe(),
            "training": {
                "episodes": self.episode,
                "updates": self.update_index,
                "learner": self.cfg.model_dump(),
            },
        }
        return export_policy(self.learner.actor, info)

    # -- checkpoints -------------------------------------------------------------------------------

    def save_checkpoint(self) -> None:
        if self.out is None:
            return
        t0 = time.perf_counter()
        state = {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "episode": self.episode,
            "update": self.update_index,
            "last_eval_episode": self._last_eval_episode,
            "learner_config": self.cfg.model_dump(),
            "env": self.env.describe(),
            "learner": self.learner.state_dict(),
        }
        atomic_write(self.out / CHECKPOINT_FILE, lambda f: torch.save(state, f))
        self.policy().save(self.out / POLICY_FILE)
        self.timings["checkpoint_s"] = self.timings.get("checkpoint_s", 0.0) + time.perf_counter() - t0

    # -- logs --------------------------------------------------------------------------------------

    def _append(self, name: str, cols: tuple[str, ...], row: dict[str, Any]) -> None:
        if self.out is None:
            return
        p = self.out / name
        new = not p.exists()
        with p.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow({k: ("" if row.get(k) is None else repr(float(row[k])) if isinstance(row.get(k), float) else row[k])
                        for k in cols})

    def _tb_writer(self):
        if self._tb is None and self._tensorboard and self.out is not None:
            try:
                # tensorboard: optional, and ~0.3 s of import paid only by a run that logs events
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard is optional; the CSV logs carry everything
                self._tensorboard = False
                return None
            # purge_step drops events past the checkpoint on resume, as the CSV truncation does
            self._tb = SummaryWriter(str(self.out / "tb"), purge_step=self.episode or None)
        return self._tb

    def _tb_scalars(self, prefix: str, row: dict[str, Any]) -> None:
        tb = self._tb_writer()
        if tb is None:
            return
        for k, v in row.items():
            if k not in ("episode", "update") and isinstance(v, (int, float)) and np.isfinite(v):
                tb.add_scalar(f"{prefix}/{k}", v, self.episode)

    # -- evaluation ----------------------------------------------------------------------------------

    def evaluate(self) -> dict[str, dict[str, float]] | None:
        if self.evaluator is None:
            return None
        t0 = time.perf_counter()
        summary = self.evaluator(self.policy())
        self.timings["eval_s"] = self.timings.get("eval_s", 0.0) + time.perf_counter() - t0
        row: dict[str, Any] = {"episode": self.episode, "update": self.update_index}
        for m, ms in summary.items():
            row[f"{m}_mean"], row[f"{m}_std"] = ms["mean"], ms["std"]
        self._append("eval.csv", EVAL_COLUMNS, row)
        self._tb_scalars("eval", {m: ms["mean"] for m, ms in summary.items()})
        self._last_eval_episode = self.episode
        self.log.info("evaluation", episode=self.episode, **{m: round(summary[m]["mean"], 4) for m in summary})
        return summary

    # -- the loop ----------------------------------------------------------------------------------

    def request_stop(self) -> None:
        """Stop after the current update, with a checkpoint (the first Ctrl-C of `dorl train`)."""
        self._stop = True

    def _seeds(self, episode: int) -> list[int]:
        cfg = self.cfg
        n = min(cfg.envs, self.env.num_envs, cfg.episodes - episode)
        return [episode_seed(cfg.seed, episode + i) for i in range(n)]

    def _rollout(self, episode: int, update: int) -> tuple[Any, float]:
        """The rollout of update number `update` (its episodes start at `episode`) and its wall
        seconds. With the bptt kernel the critic's values are added later (`fill_values`)."""
        t0 = time.perf_counter()
        critic = None if self.learner.critic_after_rollout() else self.learner.critic
        # the bptt kernel takes the actor's states and log π_old from the numpy policy that acted
        ro = collect(self.env, self.learner.actor, critic, self._seeds(episode), sample=True, timings=self.timings,
                     torch_actor=critic is not None)
        return ro, time.perf_counter() - t0

    def _start_rollout(self, episode: int) -> PendingRollout | None:
        """The rollout starting at `episode` handed to the env's workers (None: the env cannot
        fly episodes by itself); `_finish_rollout` completes it."""
        return start_collect(self.env, self.learner.actor, self._seeds(episode), sample=True,
                             torch_actor=not self.learner.critic_after_rollout())

    def _finish_rollout(self, pending: PendingRollout) -> tuple[Any, float]:
        t0 = time.perf_counter()
        critic = None if self.learner.critic_after_rollout() else self.learner.critic
        ro = finish_collect(pending, self.learner.actor, critic, timings=self.timings)
        return ro, time.perf_counter() - t0 + pending.started_s

    def iterate(self) -> dict[str, Any]:
        """One rollout + one update; returns the logged row.

        The next update's rollout needs only this update's actor, so it starts once the actor's
        minibatch steps are done (`overlap`) and is kept for the next call: with workers that fly
        whole episodes (`WorldVecEnv.runs_episodes`) it is handed to them there and the critic's
        steps run while they fly it (its torch steps, the critic's values included, follow in the
        next call, with the updated critic); with the bptt kernel and worlds stepped here it is
        collected while the critic's steps run in their thread. It is a pure function of the
        actor, the episode seeds and (seed, update index), so this changes no result; a stop or a
        resume collects it again."""
        here = (self.episode, self.update_index)
        if self._prefetched is not None and self._prefetched[0] == here:
            _, item, rollout_s = self._prefetched
            ro = item
            if isinstance(item, PendingRollout):
                ro, rollout_s = self._finish_rollout(item)
        else:
            ro, rollout_s = self._rollout(*here)
        self._prefetched = None
        return self.learn(ro, rollout_s, prefetch=True)

    def learn(self, ro: Rollout, rollout_s: float = 0.0, prefetch: bool = False) -> dict[str, Any]:
        """One PPO update on a rollout of ro.n_envs episodes — collected here (`iterate`) or
        rebuilt from a swarm's transitions (`coordinator.replay`); returns the row to log.
        `prefetch`: start the next update's rollout once the actor is updated (`iterate`)."""
        cfg = self.cfg
        n = ro.n_envs
        if n > cfg.episodes - self.episode:
            raise ValueError(f"a rollout of {n} episodes at episode {self.episode} runs past episodes={cfg.episodes}")
        t0 = time.perf_counter()
        after = (self.episode + n, self.update_index + 1)
        overlap = None
        if self.learner.critic_after_rollout():
            self.learner.fill_values(ro)
            self.timings["critic"] = self.timings.get("critic", 0.0) + time.perf_counter() - t0
        if prefetch and (self.learner.critic_after_rollout() or getattr(self.env, "runs_episodes", False)):

            def overlap() -> None:
                if after[0] < cfg.episodes and not self._stop:
                    pending = self._start_rollout(after[0])
                    if pending is not None:
                        self._prefetched = (after, pending, pending.started_s)
                    else:  # the bptt kernel, worlds stepped here: collected beside the critic's thread
                        nxt, seconds = self._rollout(*after)
                        self._prefetched = (after, nxt, seconds)

        t1 = time.perf_counter()
        rollout_s += t1 - t0
        stats = self.learner.update(ro, np.random.default_rng([cfg.seed, self.update_index, 2]), overlap)
        t2 = time.perf_counter()
        update_s = t2 - t1 - (self._prefetched[2] if self._prefetched is not None else 0.0)
        self.episode += n
        self.update_index += 1
        self.timings["rollout_s"] = self.timings.get("rollout_s", 0.0) + rollout_s
        self.timings["update_s"] = self.timings.get("update_s", 0.0) + update_s
        for k in ("actor_s", "critic_s"):  # the bptt kernel's two threads
            if k in stats:
                self.timings[k] = self.timings.get(k, 0.0) + stats[k]
        row: dict[str, Any] = {"episode": self.episode, "update": self.update_index,
                               "reward": float(ro.episode_returns().mean())}
        eps = [e["episode"] for e in ro.episodes if "episode" in e]
        for m in METRIC_NAMES:
            row[m] = float(np.mean([e[m] for e in eps])) if eps else None
        row |= {k: stats.get(k) for k in STAT_COLUMNS}
        row |= {"rollout_s": rollout_s, "update_s": update_s}
        return row

    def train(self, on_update: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
        """Train until cfg.episodes (or a stop request); returns the rows logged by this call."""
        cfg = self.cfg
        start = time.perf_counter()
        self.begin()
        rows: list[dict[str, Any]] = []
        try:
            while self.episode < cfg.episodes and not self._stop:
                before = self.episode
                row = self.iterate()
                self.record(row, before, start)
                rows.append(row)
                if on_update is not None:
                    on_update(row)
        finally:
            if self._tb is not None:
                self._tb.flush()
        self.timings["train_wall_s"] = self.timings.get("train_wall_s", 0.0) + time.perf_counter() - start
        return rows

    def begin(self) -> None:
        """What a run does before its first update: run.json, and the evaluation of the untrained
        policy (the start of the training curve) unless the run resumed past it."""
        cfg = self.cfg
        if self.out is not None:
            self.out.mkdir(parents=True, exist_ok=True)
            (self.out / "run.json").write_text(json.dumps(
                {"learner": cfg.model_dump(), "env": self.env.describe(), "meta": self.meta}, indent=2))
        if self.episode == 0 and cfg.eval_interval and self._last_eval_episode is None:
            self.evaluate()

    def record(self, row: dict[str, Any], before: int, start: float) -> None:
        """After the update that took the run from episode `before` to `self.episode`: its row in
        train.csv (wall seconds since `start`), and the evaluation and checkpoint it is due."""
        cfg = self.cfg
        row["wall_s"] = time.perf_counter() - start
        self._append("train.csv", TRAIN_COLUMNS, row)
        self._tb_scalars("train", row)
        done = self.episode >= cfg.episodes
        crossed = lambda k: k and before // k != self.episode // k  # noqa: E731
        if crossed(cfg.eval_interval) or (done and cfg.eval_interval and self._last_eval_episode != self.episode):
            row["eval"] = self.evaluate()
        if crossed(cfg.checkpoint_interval) or done or self._stop:
            self.save_checkpoint()

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
            self._tb = None
        for close in self.closers:
            close()
        self.env.close()
