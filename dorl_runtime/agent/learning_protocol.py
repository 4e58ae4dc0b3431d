"""What drones and the learner service say to each other, defined once for both sides.

A `Transition` is the one message in which a drone's own observation — its station, its
battery, what it flew — leaves it, and it goes to the learner alone: the centralised critic of
CTDE needs the joint observation of the swarm to train, although each drone acts on its own.
No drone subscribes to learn/transition; what drones tell one another stays aggregates (EPOS
responses, the observation round's sums). A swarm that flies a fixed policy sends none.

Every message is a msgpack map in an `Envelope` of kind `LEARN`; arrays travel as raw
little-endian bytes with their dtype fixed here, never pickled.

    Transition   drone → learner (put on learn/transition/<drone>; envelope sender = <drone>)
        episode, seed, t, drone, version (of the weights the drone acted with),
        obs (float32, D), action (int), reward (float64), done (bool)
    Weights      learner → drones (put on learn/weights; the reply to a get on learn/latest)
        version (≥ 0; 0 is the untrained actor), names, shapes, data (float32 bytes per array),
        meta (the policy metadata JSON string, as `policy.numpy_policy` writes it),
        digest = sha256 over (name, dtype, shape, bytes) of every array in name order

Size: the default policy (2 × 64 GRU on the 64-cell map, D = 199) is 307 KB of float32 in a
weights message of about 310 KB, inside the 1 MiB envelope limit of agent/envelope.py; a wider
network (hidden 128 is 1.1 MB) would not be, so a receiver opens learn/weights and learn/latest
with `MAX_WEIGHTS_PAYLOAD` = 16 MiB instead (a 2 × 512 GRU on the same map is 10.7 MB). Every
other key keeps the 1 MiB limit, and a transition is under 1 KB on the default map.

`from_body` raises `EnvelopeRejected(reason, detail)` with a countable reason for anything that
is not a well-formed message: "bad-body" (not a map, a field missing or of the wrong type),
"bad-shape" (an array of the wrong size, or shapes that do not fit the metadata), "nan" (NaN or
infinite values), "digest-mismatch" (the arrays are not the ones the digest names) and
"stale-version" (weights not newer than those the receiver holds). Who may send what (the
sender of a transition must be the drone it names, of the swarm) is the receiver's check.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from dorl_runtime.agent.body_fields import int_field, pack_body, unpack_body
from dorl_runtime.agent.envelope import EnvelopeRejected
from dorl_runtime.policy.numpy_policy import NumpyPolicy, PolicyFileError

LEARNER_SENDER = "learner"  # the envelope sender of everything the learner service sends
MAX_WEIGHTS_PAYLOAD = 16 << 20  # learn/weights and learn/latest only (module docstring: sizes)
MAX_OBS_DIM = 1 << 16  # an observation longer than this is no scenario of ours
MAX_ARRAYS = 64  # a policy of 8 GRU layers has 4·8 + 4 arrays
WEIGHTS_DTYPE = "<f4"
OBS_DTYPE = "<f4"


def _unpack(body: bytes, what: str, max_bin: int) -> dict:
    return unpack_body(body, what, max_bin=max_bin, max_array=4096, max_map=64)


@dataclass(frozen=True, eq=False)
class Transition:
    """Drone `drone`'s period t of an episode: what it saw, did and got."""

    episode: int
    seed: int
    t: int
    drone: int
    version: int  # of the weights it acted with
    obs: np.ndarray  # (D,) float32
    action: int
    reward: float
    done: bool  # t was the episode's last period

    def to_body(self) -> bytes:
        return pack_body({
            "episode": self.episode, "seed": self.seed, "t": self.t, "drone": self.drone,
            "version": self.version, "obs": np.ascontiguousarray(self.obs, dtype=OBS_DTYPE).tobytes(),
            "action": int(self.action), "reward": float(self.reward), "done": bool(self.done),
        })

    @classmethod
    def from_body(cls, body: bytes, obs_dim: int | None = None, n_actions: int = 9) -> Transition:
        """The transition in `body`; `obs_dim`, when given, is the only observation length accepted."""
        w = "transition"
        obj = _unpack(body, w, 4 * MAX_OBS_DIM)
        raw = obj.get("obs")
        if not isinstance(raw, bytes) or len(raw) % 4:
            raise EnvelopeRejected("bad-body", f"{w}.obs: not float32 bytes")
        obs = np.frombuffer(raw, dtype=OBS_DTYPE)
        if obs.size == 0 or (obs_dim is not None and obs.size != obs_dim):
            raise EnvelopeRejected("bad-shape", f"{w}.obs: {obs.size} values, expected {obs_dim}")
        if not np.all(np.isfinite(obs)):
            raise EnvelopeRejected("nan", f"{w}.obs: NaN or infinite values")
        reward = obj.get("reward")
        if type(reward) is not float:
            raise EnvelopeRejected("bad-body", f"{w}.reward={reward!r:.30}")
        if not np.isfinite(reward):
            raise EnvelopeRejected("nan", f"{w}.reward={reward!r}")
        done = obj.get("done")
        if type(done) is not bool:
            raise EnvelopeRejected("bad-body", f"{w}.done={done!r:.30}")
        return cls(
            episode=int_field(obj, "episode", w), seed=int_field(obj, "seed", w, 0, 2**32 - 1), t=int_field(obj, "t", w),
            drone=int_field(obj, "drone", w, 0, 10**9 - 1), version=int_field(obj, "version", w),
            obs=obs.astype(np.float32), action=int_field(obj, "action", w, 0, n_actions - 1), reward=reward, done=done,
        )


def weights_digest(arrays: Mapping[str, np.ndarray]) -> bytes:
    """sha256 over every array's name, dtype, shape and bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name], dtype=WEIGHTS_DTYPE)
        for part in (name.encode(), WEIGHTS_DTYPE.encode(), repr(tuple(a.shape)).encode()):
            h.update(len(part).to_bytes(4, "little"))
            h.update(part)
        h.update(a.nbytes.to_bytes(8, "little"))
        h.update(a.tobytes())
    return h.digest()


@dataclass(frozen=True, eq=False)
class Weights:
    """Version `version` of the shared actor, as the named float32 arrays of `NumpyPolicy`."""

    version: int
    arrays: Mapping[str, np.ndarray]  # float32, by torch state-dict name
    meta: str  # the policy metadata, JSON
    digest: bytes

    @classmethod
    def of(cls, version: int, policy: NumpyPolicy) -> Weights:
        if version < 0:
            raise ValueError(f"weights version {version}: must be >= 0")
        arrays = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in policy.arrays.items()}
        return cls(version, arrays, json.dumps(policy.meta, sort_keys=True), weights_digest(arrays))

    def policy(self) -> NumpyPolicy:
        return NumpyPolicy(dict(self.arrays), json.loads(self.meta))

    def to_body(self) -> bytes:
        names = sorted(self.arrays)
        return pack_body({
            "version": self.version, "names": names,
            "shapes": [list(np.shape(self.arrays[n])) for n in names],
            "data": [np.ascontiguousarray(self.arrays[n], dtype=WEIGHTS_DTYPE).tobytes() for n in names],
            "meta": self.meta, "digest": self.digest,
        })

    @classmethod
    def from_body(cls, body: bytes, newer_than: int = -1) -> Weights:
        """The weights in `body`, checked: digest, finite values, the shapes the metadata's network
        needs (`NumpyPolicy`'s validation), and a version above `newer_than`."""
        w = "weights"
        obj = _unpack(body, w, MAX_WEIGHTS_PAYLOAD)
        version = int_field(obj, "version", w)
        if version <= newer_than:
            raise EnvelopeRejected("stale-version", f"{w} version {version}, {newer_than} already held")
        names, shapes, data, meta, digest = (obj.get(k) for k in ("names", "shapes", "data", "meta", "digest"))
        if (not isinstance(names, list) or not 0 < len(names) <= MAX_ARRAYS or not isinstance(shapes, list)
                or not isinstance(data, list) or not len(names) == len(shapes) == len(data)
                or not all(isinstance(n, str) and len(n) <= 64 for n in names) or len(set(names)) != len(names)):
            raise EnvelopeRejected("bad-body", f"{w}: names, shapes and data must be lists of one entry per array")
        if not isinstance(meta, str) or not isinstance(digest, bytes):
            raise EnvelopeRejected("bad-body", f"{w}: meta (a JSON string) or digest (bytes) missing")
        arrays: dict[str, np.ndarray] = {}
        for name, shape, raw in zip(names, shapes, data):
            if (not isinstance(shape, list) or len(shape) > 4
                    or not all(type(x) is int and 0 <= x <= MAX_WEIGHTS_PAYLOAD for x in shape)):
                raise EnvelopeRejected("bad-shape", f"{w}.{name}: shape {shape!r:.40}")
            if not isinstance(raw, bytes) or len(raw) != 4 * int(np.prod(shape, dtype=np.int64)):
                raise EnvelopeRejected("bad-shape", f"{w}.{name}: {len(raw) if isinstance(raw, bytes) else '?'} "
                                       f"bytes for shape {shape}")
            arrays[name] = np.frombuffer(raw, dtype=WEIGHTS_DTYPE).reshape(shape).astype(np.float32)
        if weights_digest(arrays) != digest:
            raise EnvelopeRejected("digest-mismatch", f"{w} version {version}")
        for name, a in arrays.items():
            if not np.all(np.isfinite(a)):
                raise EnvelopeRejected("nan", f"{w}.{name}: NaN or infinite values")
        try:
            info = json.loads(meta)
        except json.JSONDecodeError as err:
            raise EnvelopeRejected("bad-body", f"{w}.meta: not JSON ({err.msg})") from None
        if not isinstance(info, dict):
            raise EnvelopeRejected("bad-body", f"{w}.meta: not a JSON object")
        try:
            NumpyPolicy(arrays, info)
        except (PolicyFileError, TypeError, ValueError) as err:
            raise EnvelopeRejected("bad-shape", f"{w}: {err}") from None
        return cls(version, arrays, meta, digest)
