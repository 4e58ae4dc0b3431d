"""The policy a drone ships: plain named arrays and a numpy forward pass (no torch).

The actor is input layer norm → a stacked GRU (PyTorch's gate equations) → a linear head of 9
logits, one step per period, its hidden state carried across the periods of an episode. The
learner exports it with `dorl_runtime.coordinator.policy.export_policy`; agents, `dorl evaluate`
and the swarm load it with `NumpyPolicy.load`, so an agent process never imports torch.

Every row of a batch is computed independently of the others (`_rowwise_matmul`), so a drone
that runs its own (1, D) row gets bit for bit the logits and state of its row in the learner's
batch of all drones: the swarm then samples exactly the actions `dorl train` samples.

A policy file is one `.npz` (no pickles): the arrays under their torch state-dict names
(`norm.weight`, `gru.weight_ih_l0`, …, `head.bias`) and `__meta__`, a JSON string describing the
network, the observation it expects and how it was trained. It is written atomically.
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dorl_runtime.atomic import atomic_write

POLICY_FORMAT = "dorl-policy"
POLICY_VERSION = 1
META_KEY = "__meta__"


class PolicyFileError(ValueError):
    """A policy file is missing, damaged or does not fit the scenario; the message says which."""


def softmax(logits: np.ndarray) -> np.ndarray:
    """Row-wise softmax in float64, the probabilities both trainer and agents sample from."""
    z = np.asarray(logits, dtype=np.float64)
    z = z - z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def sample_actions(probs: np.ndarray, uniforms: np.ndarray) -> np.ndarray:
    """Inverse-CDF sampling: the action whose cumulative probability first exceeds u.

    Taking the uniforms as an argument lets the learner and an agent draw the same action from
    the same probabilities and random numbers (and lets tests check exactly that).
    """
    cdf = np.cumsum(probs, axis=-1)
    idx = (cdf <= np.asarray(uniforms)[..., None]).sum(-1)
    return np.minimum(idx, probs.shape[-1] - 1).astype(np.int64)


def _rowwise_matmul(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """x @ w.T, each row of x its own (1, D) @ (D, K) product.

    A BLAS matrix product splits its sums differently for different batch sizes (rows of
    X @ W.T and row-by-row products differ by ~1e-13), which would make a drone's own row differ
    from its row in a batch. As a stack of (1, D) rows, numpy's matmul makes the same BLAS call
    for every row whatever the batch (without a Python loop), and its result does not depend on
    where in memory the row or the weights lie (tests/test_streams.py checks both).
    """
    x = np.ascontiguousarray(x, dtype=np.float64)  # a strided row would take another BLAS path
    return np.matmul(x[:, None, :], w.T)[:, 0, :]


def _sigmoid(x: np.ndarray) -> np.ndarray:
    """1/(1+e^-x) from e^-|x| ≤ 1, so nothing overflows. Both gates use exp, not np.tanh: for
    float64 numpy's exp is ~5× faster, and tanh was most of a forward pass. Both are within
    ~2e-16 of the exact values."""
    e = np.exp(-np.abs(x))
    return np.where(x >= 0, 1.0, e) / (1.0 + e)


def _tanh(x: np.ndarray) -> np.ndarray:
    e = np.exp(-2.0 * np.abs(x))
    return np.copysign((1.0 - e) / (1.0 + e), x)


@dataclass(frozen=True)
class NumpyPolicy:
    arrays: Mapping[str, np.ndarray]
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        m = self.meta
        for key in ("obs_dim", "n_actions", "hidden", "layers", "feature_norm", "agent_ids"):
            if key not in m:
                raise PolicyFileError(f"policy metadata lacks {key!r}")
        D, H, A, n_ids = int(m["obs_dim"]), int(m["hidden"]), int(m["n_actions"]), int(m["agent_ids"])
        want: dict[str, tuple[int, ...]] = {"head.weight": (A, H), "head.bias": (A,)}
        if m["feature_norm"]:
            want |= {"norm.weight": (D + n_ids,), "norm.bias": (D + n_ids,)}
        for k in range(int(m["layers"])):
            inp = D + n_ids if k == 0 else H
            want |= {
                f"gru.weight_ih_l{k}": (3 * H, inp),
                f"gru.weight_hh_l{k}": (3 * H, H),
                f"gru.bias_ih_l{k}": (3 * H,),
                f"gru.bias_hh_l{k}": (3 * H,),
            }
        for name, shape in want.items():
            if name not in self.arrays:
                raise PolicyFileError(f"policy has no array {name!r} (a {m['layers']}-layer GRU of {H} units needs it)")
            got = tuple(np.shape(self.arrays[name]))
            if got != shape:
                raise PolicyFileError(f"policy array {name!r} has shape {got}, expected {shape}")
            if not np.all(np.isfinite(self.arrays[name])):
                raise PolicyFileError(f"policy array {name!r} holds NaN or infinite values")
        # float64 copies: a forward pass in double precision is both exact enough to match torch's
        # float32 to ~1e-6 and independent of BLAS summation order at that level.
        object.__setattr__(self, "_w", {k: np.asarray(v, dtype=np.float64) for k, v in self.arrays.items()})

    def __reduce__(self):
        # pickled (to the trainer's worker processes, `WorldVecEnv.start_episodes`) as its arrays
        # and metadata: the float64 copies, half again as large, are rebuilt there, not sent
        return (NumpyPolicy, (dict(self.arrays), dict(self.meta)))

    # -- shape of things -------------------------------------------------------------------

    @property
    def obs_dim(self) -> int:
        return int(self.meta["obs_dim"])

    @property
    def n_actions(self) -> int:
        return int(self.meta["n_actions"])

    @property
    def agent_ids(self) -> int:
        """0, or the swarm size whose one-hot ids the policy expects appended."""
        return int(self.meta["agent_ids"])

    def initial_state(self, batch: int) -> np.ndarray:
        return np.zeros((int(self.meta["layers"]), batch, int(self.meta["hidden"])))

    def check_fits(self, obs_dim: int, drones: int) -> None:
        """Refuse, with the reason, a scenario whose observations this policy cannot read."""
        if obs_dim != self.obs_dim:
            scen = self.meta.get("scenario", {})
            raise PolicyFileError(
                f"the policy reads observations of {self.obs_dim} values but this scenario gives "
                f"{obs_dim} (stations + 1 + 3·cells + 2); it was trained on "
                f"{scen.get('grid', '?')} cells with {scen.get('stations', '?')} stations"
            )
        if self.agent_ids and drones != self.agent_ids:
            raise PolicyFileError(
                f"the policy was trained with drone ids for {self.agent_ids} drones; it cannot run {drones}"
            )

    # -- forward -----------------------------------------------------------------------------

    def _inputs(self, obs: np.ndarray, ids: np.ndarray | None) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.obs_dim:
            raise ValueError(f"observations must be (batch, {self.obs_dim}), got {x.shape}")
        if self.agent_ids:
            ids = np.arange(len(x)) if ids is None else np.asarray(ids)
            x = np.concatenate([x, np.eye(self.agent_ids)[ids]], axis=1)
        if self.meta["feature_norm"]:
            # per-row reductions over a contiguous row: the same sums for any batch size
            x = np.ascontiguousarray(x)
            w = self._w  # type: ignore[attr-defined]
            mu = x.mean(1, keepdims=True)
            var = ((x - mu) ** 2).mean(1, keepdims=True)
            x = (x - mu) / np.sqrt(var + float(self.meta.get("norm_eps", 1e-5))) * w["norm.weight"] + w["norm.bias"]
        return x

    def forward(
        self, obs: np.ndarray, state: np.ndarray, ids: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """One period: (batch, obs_dim) observations and (layers, batch, hidden) state →
        (batch, n_actions) logits and the next state. `ids` are the rows' drone indices (only for
        a policy with agent ids; default: row b is drone b)."""
        w = self._w  # type: ignore[attr-defined]
        x = self._inputs(obs, ids)
        H = int(self.meta["hidden"])
        new = np.empty_like(state, dtype=np.float64)
        for k in range(int(self.meta["layers"])):
            h = np.asarray(state[k], dtype=np.float64)
            gi = _rowwise_matmul(x, w[f"gru.weight_ih_l{k}"]) + w[f"gru.bias_ih_l{k}"]
            gh = _rowwise_matmul(h, w[f"gru.weight_hh_l{k}"]) + w[f"gru.bias_hh_l{k}"]
            # elementwise from here on: + and × are exact whatever the memory layout, and exp
            # always gets a fresh contiguous array, so a batch takes the same path as one row
            r = _sigmoid(gi[:, :H] + gh[:, :H])
            z = _sigmoid(gi[:, H : 2 * H] + gh[:, H : 2 * H])
            n = _tanh(gi[:, 2 * H :] + r * gh[:, 2 * H :])
            h = (1.0 - z) * n + z * h
            new[k] = h
            x = h
        return _rowwise_matmul(x, w["head.weight"]) + w["head.bias"], new

    def act(
        self,
        obs: np.ndarray,
        state: np.ndarray,
        rng: np.random.Generator | None = None,
        ids: np.ndarray | None = None,
        uniforms: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(actions, probabilities, next state): sampled with `uniforms` (one per row, e.g. each
        drone's `env.streams.action_uniform`) or with uniforms drawn from `rng`; the most likely
        action with neither."""
        if rng is not None and uniforms is not None:
            raise ValueError("pass either rng or uniforms to sample actions, not both")
        logits, state = self.forward(obs, state, ids)
        probs = softmax(logits)
        if rng is not None:
            uniforms = rng.random(len(probs))
        if uniforms is None:
            actions = probs.argmax(-1).astype(np.int64)
        else:
            if np.shape(uniforms) != (len(probs),):
                raise ValueError(f"need one uniform per row ({len(probs)}), got shape {np.shape(uniforms)}")
            actions = sample_actions(probs, uniforms)
        return actions, probs, state

    # -- files -------------------------------------------------------------------------------

    def save(self, path: str | Path) -> Path:
        return save_policy_arrays(path, self.arrays, self.meta)

    @classmethod
    def load(cls, path: str | Path) -> "NumpyPolicy":
        p = Path(path)
        if not p.is_file():
            raise PolicyFileError(f"{p}: no such policy file")
        try:
            with np.load(p, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
            raise PolicyFileError(f"{p}: not a readable policy .npz ({err})") from None
        if META_KEY not in data:
            raise PolicyFileError(f"{p}: no {META_KEY} entry; is this a dorl policy file (policy.npz)?")
        try:
            meta = json.loads(str(data.pop(META_KEY)))
        except json.JSONDecodeError as err:
            raise PolicyFileError(f"{p}: damaged metadata ({err})") from None
        if meta.get("format") != POLICY_FORMAT:
            raise PolicyFileError(f"{p}: format {meta.get('format')!r} is not {POLICY_FORMAT!r}")
        if meta.get("version") != POLICY_VERSION:
            raise PolicyFileError(f"{p}: policy version {meta.get('version')!r}, this runtime reads {POLICY_VERSION}")
        try:
            return cls(data, meta)
        except PolicyFileError as err:
            raise PolicyFileError(f"{p}: {err}") from None


def save_policy_arrays(path: str | Path, arrays: Mapping[str, np.ndarray], meta: dict[str, Any]) -> Path:
    """Write arrays + JSON metadata to `path` atomically (temp file in the same folder, fsync,
    rename), so a reader never sees half a policy."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    meta = {"format": POLICY_FORMAT, "version": POLICY_VERSION, **meta}
    return atomic_write(
        p, lambda f: np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()}, **{META_KEY: np.array(json.dumps(meta))})
    )


class PolicyRunner:
    """Runs a policy through one episode: keeps the GRU state across periods.

    `runner(obs) -> actions` is the callable `dorl_runtime.env.episodes.run_episode` expects;
    make a fresh runner (or call `reset`) per episode. Greedy (most likely action) unless an rng
    is given.
    """

    def __init__(self, policy: NumpyPolicy, drones: int, rng: np.random.Generator | None = None) -> None:
        self.policy, self.drones, self.rng = policy, drones, rng
        self.reset()

    def reset(self) -> None:
        self.state = self.policy.initial_state(self.drones)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        actions, _, self.state = self.policy.act(obs, self.state, self.rng)
        return actions
