"""The drone ↔ learner messages and a learning drone's side of them: every message survives the
wire unchanged, its bytes stay what they are, anything hostile is refused with a countable reason,
and a drone swaps its policy between episodes only."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys

import msgpack
import numpy as np
import pytest

from dorl_runtime.agent.drone import DroneBrain, DroneError
from dorl_runtime.agent.envelope import MAX_PAYLOAD, Envelope, EnvelopeRejected, Kind
from dorl_runtime.agent.flight import EpisodeLog
from dorl_runtime.agent.keys import Keys
from dorl_runtime.agent.learning import DroneLearning, LearningError
from dorl_runtime.agent.learning_protocol import (
    LEARNER_SENDER, MAX_WEIGHTS_PAYLOAD, Transition, Weights, weights_digest,
)
from dorl_runtime.agent.runtime import AgentData, AgentRuntime
from dorl_runtime.config import apply_overrides, build_config
from dorl_runtime.env.traffic.testbed import load_testbed
from dorl_runtime.methods.evaluation import resolve_policy_path
from dorl_runtime.policy.numpy_policy import NumpyPolicy
from dorl_runtime.world.core import WorldCore

TR = Transition(episode=4, seed=123456, t=1, drone=2, version=3, obs=np.arange(5, dtype=np.float32) / 4,
                action=7, reward=-0.25, done=True)


def tiny_policy(obs_dim: int = 5, hidden: int = 4, seed: int = 0) -> NumpyPolicy:
    """A 1-layer GRU policy of the given sizes (the shapes `NumpyPolicy` checks)."""
    rng = np.random.default_rng(seed)
    H, D = hidden, obs_dim
    shapes = {"norm.weight": (D,), "norm.bias": (D,), "gru.weight_ih_l0": (3 * H, D), "gru.weight_hh_l0": (3 * H, H),
              "gru.bias_ih_l0": (3 * H,), "gru.bias_hh_l0": (3 * H,), "head.weight": (9, H), "head.bias": (9,)}
    arrays = {k: rng.standard_normal(s).astype(np.float32) for k, s in shapes.items()}
    meta = {"obs_dim": D, "n_actions": 9, "hidden": H, "layers": 1, "feature_norm": True, "agent_ids": 0}
    return NumpyPolicy(arrays, meta)


def body_of(weights: Weights, **changes) -> bytes:
    obj = msgpack.unpackb(weights.to_body(), raw=False)
    obj.update(changes)
    return msgpack.packb(obj, use_bin_type=True)


# --- Transition ---------------------------------------------------------------------------------


def test_a_transition_round_trips_with_fixed_dtypes():
    back = Transition.from_body(TR.to_body(), obs_dim=5)
    assert (back.episode, back.seed, back.t, back.drone, back.version, back.action, back.reward, back.done) == \
        (4, 123456, 1, 2, 3, 7, -0.25, True)
    assert back.obs.dtype == np.float32 and np.array_equal(back.obs, TR.obs)


def test_the_transition_wire_bytes_are_stable():
    # golden: a change here changes what every drone and learner already deployed reads
    body = Transition(1, 2, 0, 3, 0, np.array([0.5], dtype=np.float32), 4, 1.5, False).to_body()
    assert body == msgpack.packb({
        "episode": 1, "seed": 2, "t": 0, "drone": 3, "version": 0, "obs": b"\x00\x00\x00\x3f",
        "action": 4, "reward": 1.5, "done": False,
    }, use_bin_type=True)


@pytest.mark.parametrize("change, reason", [
    ({"obs": np.array([np.nan, 0, 0, 0, 0], dtype="<f4").tobytes()}, "nan"),
    ({"reward": float("inf")}, "nan"),
    ({"obs": np.zeros(6, dtype="<f4").tobytes()}, "bad-shape"),
    ({"obs": b"\x00\x00\x00"}, "bad-body"),
    ({"action": 9}, "bad-body"),
    ({"action": -1}, "bad-body"),
    ({"reward": 1}, "bad-body"),
    ({"done": 1}, "bad-body"),
    ({"seed": 2**32}, "bad-body"),
    ({"episode": "4"}, "bad-body"),
], ids=["nan-obs", "inf-reward", "long-obs", "ragged-obs", "action-9", "action-neg", "int-reward", "int-done",
        "big-seed", "str-episode"])
def test_hostile_transitions_are_refused_by_reason(change, reason):
    obj = msgpack.unpackb(TR.to_body(), raw=False)
    obj.update(change)
    with pytest.raises(EnvelopeRejected) as err:
        Transition.from_body(msgpack.packb(obj, use_bin_type=True), obs_dim=5)
    assert err.value.reason == reason


@pytest.mark.parametrize("garbage", [b"", b"\xc1", msgpack.packb([1, 2]), msgpack.packb({"obs": 3})])
def test_garbage_is_no_transition(garbage):
    with pytest.raises(EnvelopeRejected) as err:
        Transition.from_body(garbage)
    assert err.value.reason == "bad-body"


# --- Weights ------------------------------------------------------------------------------------


def test_weights_round_trip_and_rebuild_the_policy():
    policy = tiny_policy()
    w = Weights.of(5, policy)
    back = Weights.from_body(w.to_body())
    assert back.version == 5 and back.digest == w.digest and json.loads(back.meta) == policy.meta
    assert sorted(back.arrays) == sorted(policy.arrays)
    assert all(np.array_equal(back.arrays[k], policy.arrays[k]) and back.arrays[k].dtype == np.float32
               for k in policy.arrays)
    obs = np.ones((1, 5))
    got, want = back.policy().forward(obs, back.policy().initial_state(1)), policy.forward(obs, policy.initial_state(1))
    assert np.array_equal(got[0], want[0])


def test_the_digest_is_sha256_over_names_dtypes_shapes_and_bytes_in_name_order():
    arrays = {"b": np.array([1.0], dtype=np.float32), "a": np.zeros((1, 2), dtype=np.float32)}
    h = hashlib.sha256()
    for name, a in (("a", arrays["a"]), ("b", arrays["b"])):
        for part in (name.encode(), b"<f4", repr(a.shape).encode()):
            h.update(len(part).to_bytes(4, "little") + part)
        h.update(a.nbytes.to_bytes(8, "little") + a.tobytes())
    assert weights_digest(arrays) == h.digest()
    assert weights_digest({"a": arrays["a"].reshape(2, 1), "b": arrays["b"]}) != h.digest(), "shapes count"


def test_hostile_weights_are_refused_by_reason():
    w = Weights.of(2, tiny_policy())
    names = sorted(w.arrays)
    data = [w.arrays[n].tobytes() for n in names]
    tampered = list(data)
    tampered[0] = b"\x00\x00\x80\x7f" + tampered[0][4:]  # one value changed: the digest no longer holds
    nan_arrays = {n: a.copy() for n, a in w.arrays.items()}
    nan_arrays[names[0]][0] = np.nan
    nan = Weights(2, nan_arrays, w.meta, weights_digest(nan_arrays))  # a NaN array with a true digest
    small = Weights.of(2, tiny_policy(hidden=3))  # true to itself, not to the metadata of hidden 4
    wrong_meta = Weights(2, small.arrays, w.meta, small.digest)
    cases = [
        (body_of(w, data=tampered), "digest-mismatch"),
        (nan.to_body(), "nan"),
        (wrong_meta.to_body(), "bad-shape"),
        (body_of(w, shapes=[[7]] * len(names)), "bad-shape"),
        (body_of(w, meta="{not json"), "bad-body"),
        (body_of(w, names=names[:-1]), "bad-body"),
        (b"\x93", "bad-body"),
    ]
    for body, reason in cases:
        with pytest.raises(EnvelopeRejected) as err:
            Weights.from_body(body)
        assert err.value.reason == reason, (reason, err.value)
    with pytest.raises(EnvelopeRejected) as err:
        Weights.from_body(w.to_body(), newer_than=2)
    assert err.value.reason == "stale-version"


def test_the_default_policy_fits_an_envelope_and_wider_ones_the_weights_limit():
    shipped = NumpyPolicy.load(resolve_policy_path(None, "do-rl"))
    payload = Envelope("s", Kind.LEARN, LEARNER_SENDER, 1, 0, 0, "", -1, Weights.of(0, shipped).to_body()).encode()
    assert 300_000 < len(payload) < MAX_PAYLOAD, len(payload)
    wide = Weights.of(0, tiny_policy(obs_dim=199, hidden=512)).to_body()  # one layer of 512 on the default map
    assert MAX_PAYLOAD < len(wide) < MAX_WEIGHTS_PAYLOAD


# --- a learning drone ---------------------------------------------------------------------------


@pytest.fixture()
def drone():
    """A real brain and runtime of drone 1 of 3, the world it flies in, and the puts it makes."""
    cfg = apply_overrides(build_config({}), ["drones=3", "periods=2", "split=train"])
    brain = DroneBrain(cfg, 1, "do-rl", None, sample=True, learning=True)
    puts: list[tuple[str, bytes]] = []
    rt = AgentRuntime(AgentData(1, None, None, (0, 1, 2)), Keys("t"), 7, put=lambda k, p: puts.append((k, p)),
                      set_timer=lambda *a: None, cancel_timer=lambda *a: None)
    world = WorldCore(cfg, load_testbed(cfg.testbed).values)
    return DroneLearning(brain, rt, lambda k, p: puts.append((k, p))), world, puts


def weights_payload(version: int, policy: NumpyPolicy, sender: str = LEARNER_SENDER, kind: Kind = Kind.LEARN) -> bytes:
    return Envelope("t", kind, sender, 1, version, 0, "", -1, Weights.of(version, policy).to_body()).encode()


def test_a_learning_drone_installs_between_episodes_only(drone):
    learning, world, puts = drone
    brain = learning.brain
    D = brain.obs_dim
    first = world.start_episode(0, 11)
    with pytest.raises(LearningError):
        learning.on_episode(first, EpisodeLog(0))  # no weights yet: it cannot fly
    assert learning.on_weights_payload(weights_payload(0, tiny_policy(D)))
    assert learning.version == 0, "between episodes: installed at once"
    assert [p for k, p in puts if k == "dorl/t/report/1"], "and reported"
    # GIVEN an episode under way
    log = EpisodeLog(0)
    learning.on_episode(first, log)
    brain.reset(first)
    decision = brain.decide()
    # WHEN a newer version arrives mid-episode THEN it waits for the next episode
    assert learning.on_weights_payload(weights_payload(1, tiny_policy(D, seed=1)))
    assert learning.version == 0 and learning.newest == 1
    with pytest.raises(DroneError):
        brain.install_policy(tiny_policy(D))
    brain.candidates()
    flight = brain.flight(0)
    readings = world.on_flight(1, flight)
    reward = brain.land(brain.observation_plan(readings.values).vector(0))
    learning.on_period(decision, reward, False)
    key, payload = puts[-1]
    assert key == "dorl/t/learn/transition/1"
    sent = Transition.from_body(msgpack.unpackb(payload, raw=False)[-1], obs_dim=D)
    assert (sent.episode, sent.seed, sent.t, sent.drone, sent.version, sent.action) == (0, 11, 0, 1, 0, decision.action)
    assert np.array_equal(sent.obs, decision.obs) and sent.reward == reward and not sent.done
    assert log.comm["transitions"] == [1, len(payload)]
    assert log.comm["weights"][0] == 2, "the version fetched before the episode counts in it, and the one during it"
    learning.on_episode(world.start_episode(1, 12), EpisodeLog(1))
    assert learning.version == 1, "the next episode flies the newest version"


def test_a_learning_drone_refuses_hostile_weights_and_counts_them(drone):
    learning, _, _ = drone
    D = learning.brain.obs_dim
    assert learning.on_weights_payload(weights_payload(3, tiny_policy(D)))
    assert not learning.on_weights_payload(weights_payload(3, tiny_policy(D))), "the same version again: ignored"
    refused = [
        weights_payload(2, tiny_policy(D)),  # older than the one held
        weights_payload(4, tiny_policy(D), sender="0"),  # not the learner
        weights_payload(4, tiny_policy(D), kind=Kind.WORLD),
        weights_payload(4, tiny_policy(5)),  # a network for another map
        b"\x00" * 10,
    ]
    for p in refused:
        assert not learning.on_weights_payload(p)
    assert learning.version == 3
    assert dict(learning.rt.meter.rejected) == {"stale-version": 1, "bad-sender": 2, "bad-shape": 1,
                                                "not-msgpack": 1}


@pytest.mark.parametrize("args, says", [
    (["--method", "do-rl", "--train", "--policy", "p.npz"], "exclude each other"),
    (["--method", "epos", "--train"], "--train is for --method do-rl"),
    (["--method", "do-rl"], "or --train"),
    (["--method", "do-rl", "--train", "--weights-timeout", "0"], "--weights-timeout 0"),
])
def test_the_agent_command_line_checks_its_learning_options(args, says):
    proc = subprocess.run([sys.executable, "-m", "dorl_runtime.agent", "--id", "0", "--connect", "tcp/127.0.0.1:9",
                           *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and says in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
