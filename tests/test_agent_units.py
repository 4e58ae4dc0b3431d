"""Sans-I/O pieces of the agent runtime: membership, envelopes, fault plans, counters, and the
view agreement of several runtimes joined by an in-memory bus (no network, no clock)."""

from __future__ import annotations

import itertools
from dataclasses import replace
import random

import msgpack
import numpy as np
import pytest

from dorl_runtime.agent.commands import CTL_SENDER, RunCommand
from dorl_runtime.agent.envelope import Envelope, EnvelopeRejected, Kind, open_envelope, pack_map
from dorl_runtime.agent.keys import Keys
from dorl_runtime.agent.membership import Membership, digest
from dorl_runtime.agent.runtime import AgentData, AgentRuntime
from dorl_runtime.epos.dataset import read_dataset
from dorl_runtime.epos.engine import run_cores
from dorl_runtime.epos.problem import EposConfig
from dorl_runtime.swarm.faults import FaultPlanError, parse_plan
from dorl_runtime.swarm.synthetic import write_synthetic_dataset
from dorl_runtime.swarm.wirebytes import parse_ss

# --- membership ---------------------------------------------------------------------------------


def test_repeated_and_stale_deletes_are_no_ops():
    m = Membership()
    assert m.put("3", 10)
    assert not m.put("3", 10)  # the history replay of a token we already know
    assert m.put("3", 11)  # a restarted process: newer incarnation replaces the old
    assert not m.delete("3", 10)  # the old incarnation's late DELETE must not remove the new one
    assert "3" in m
    assert m.delete("3", 11)
    assert not m.delete("3", 11)  # Zenoh can repeat a DELETE
    assert "3" not in m and m.duplicate_deletes == 2


def test_digest_is_order_free_and_numeric():
    assert digest([10, 2, 1]) == digest(["1", "2", "10"])
    assert digest([1, 2]) != digest([1, 2, 3])
    m = Membership()
    for a in ("10", "2", "1"):
        m.put(a, 1)
    assert m.members == ("1", "2", "10")


# --- envelopes ----------------------------------------------------------------------------------


def _env(**kw) -> Envelope:
    base = dict(swarm="s1", kind=Kind.EPOS, sender="4", incarnation=7, run=0, epoch=1, view="ab",
                iteration=3, body=b"x")
    base.update(kw)
    return Envelope(**base)


def test_envelope_round_trip_and_golden_bytes():
    env = _env()
    assert open_envelope(env.encode(), "s1") == env
    # An accidental change of the envelope layout must fail here loudly.
    assert env.encode().hex() == "9ba4646f726c01a2733101a134070001a2616203c40178"


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"", "not-msgpack"),
        (b"\xc1", "not-msgpack"),
        (msgpack.packb({"a": 1}), "not-envelope"),
        (msgpack.packb(["dorl", 2, "s1", 1, "4", 7, 0, 1, "ab", 3, b"x"]), "schema-version"),
        (_env(swarm="other").encode(), "wrong-swarm"),
        (msgpack.packb(["dorl", 1, "s1", 99, "4", 7, 0, 1, "ab", 3, b"x"]), "bad-kind"),
        (msgpack.packb(["dorl", 1, "s1", 1, "4", -1, 0, 1, "ab", 3, b"x"]), "bad-field"),
        (msgpack.packb(["dorl", 1, "s1", 1, "4", 7, 0, 1, "ab", 3, "not-bytes"]), "bad-field"),
        (b"\x00" * (2 << 20), "oversized"),
    ],
)
def test_bad_envelopes_are_rejected_with_a_reason(payload, reason):
    with pytest.raises(EnvelopeRejected) as err:
        open_envelope(payload, "s1")
    assert err.value.reason == reason


def test_random_bytes_only_ever_raise_rejected():
    rng = random.Random(0)
    good = _env().encode()
    for _ in range(3000):
        if rng.random() < 0.5:
            data = bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 64)))
        else:  # mutate a valid envelope: the nastier inputs
            data = bytearray(good)
            for _ in range(rng.randint(1, 4)):
                data[rng.randrange(len(data))] = rng.getrandbits(8)
            data = bytes(data)
        try:
            open_envelope(data, "s1")
        except EnvelopeRejected:
            pass


# --- run commands -------------------------------------------------------------------------------


@pytest.mark.parametrize("command", [
    RunCommand(0, EposConfig()),
    RunCommand(3, EposConfig(global_cost="var", local_cost="pref", alpha=(0.1, 0.2, 0.0), beta=0.3,
                             iterations=7, children=3, seed=9, timeout=1.5, converge_after=4,
                             arithmetic="reference"),
               mode="all-to-all", warm=False, all_sparse=True),
])
def test_run_command_round_trip(command):
    # through msgpack, as it travels
    wire_map = msgpack.unpackb(pack_map(command.to_map()), strict_map_key=False)
    assert RunCommand.from_map(wire_map) == command


@pytest.mark.parametrize(
    "change, words",
    [
        ({"run": "1"}, "run missing or not int"),
        ({"epos": None}, "epos missing or not dict"),
        ({"mode": "ring"}, "mode 'ring'"),
        ({"warm": 1}, "warm"),
        ({"epos.iterations": None}, "epos.iterations missing"),
        ({"epos.seed": True}, "epos.seed missing or not int"),
        ({"epos.alpha": "x"}, "epos.alpha must be a number or a list of numbers"),
        ({"epos.beta": []}, "epos.beta must be a number or a list of numbers"),
        ({"epos.timeout": "2"}, "epos.timeout"),
        ({"epos.global_cost": "nope"}, "global_cost 'nope'"),
        ({"epos.alpha": 2.0}, "alpha must be in [0, 1]"),
        ({"epos.all_sparse": "yes"}, "epos.all_sparse"),
    ],
)
def test_malformed_run_command_names_the_field(change, words):
    body = RunCommand(1, EposConfig(timeout=1.0)).to_map()
    for field, value in change.items():
        target, _, name = field.rpartition(".")
        (body[target] if target else body)[name] = value
    with pytest.raises(EnvelopeRejected) as err:
        RunCommand.from_map(body)
    assert err.value.reason == "bad-body"
    assert words in err.value.detail


# --- fault plans --------------------------------------------------------------------------------


def test_fault_plan_is_seeded_and_validated():
    data = {"seed": 5, "fault": [
        {"action": "kill", "at_iteration": 3, "random": 2},
        {"action": "freeze", "at_s": 0.5, "agents": ["root"], "duration_s": 1.5},
        {"action": "delay", "at_s": 1, "agents": [2], "delay_ms": 40},
    ]}
    a = parse_plan(data, list(range(16)))
    b = parse_plan(data, list(range(16)))
    assert a == b and len(a.faults[0].agents) == 2
    assert a.faults[1].agents == ("root",) and a.faults[1].duration_s == 1.5
    assert a.needs_netns  # the delay fault
    other = parse_plan({**data, "seed": 6}, list(range(16)))
    assert other.faults[0].agents != a.faults[0].agents or other.seed != a.seed


@pytest.mark.parametrize(
    "fault, words",
    [
        ({"action": "explode", "at_s": 1, "agents": [1]}, "action"),
        ({"action": "kill", "agents": [1]}, "exactly one of at_s or at_iteration"),
        ({"action": "kill", "at_s": 1, "at_iteration": 2, "agents": [1]}, "exactly one"),
        ({"action": "kill", "at_s": 1}, "or random = N"),
        ({"action": "kill", "at_s": 1, "agents": [99]}, "not one of the swarm's ids"),
        ({"action": "delay", "at_s": 1, "agents": [1]}, "delay_ms > 0"),
        ({"action": "kill", "at_s": -1, "agents": [1]}, "at_s"),
        ({"action": "kill", "at_s": 1, "agents": [1], "when": 3}, "unknown field"),
        ({"action": "heal", "at_s": 1, "agents": [1], "duration_s": 2}, "no meaning"),
    ],
)
def test_bad_fault_plans_name_the_problem(fault, words):
    with pytest.raises(FaultPlanError, match=words):
        parse_plan({"fault": [fault]}, [0, 1, 2])


def test_ss_counters_parse():
    text = ("0 0 127.0.0.1:7447 127.0.0.1:5000\n\t bbr bytes_sent:12 bytes_acked:10 bytes_received:99 x\n"
            "0 0 127.0.0.1:7447 127.0.0.1:5002\n\t cubic bytes_acked:1 bytes_received:2\n")
    assert parse_ss(text) == {"127.0.0.1:5000": (10, 99), "127.0.0.1:5002": (1, 2)}


def test_keys_parse_alive():
    k = Keys("s1")
    assert k.parse_alive(k.alive("12", 99)) == ("12", 99)
    assert k.parse_alive("dorl/s2/alive/12/99") is None
    assert k.parse_alive("dorl/s1/alive/12/x") is None
    with pytest.raises(ValueError):
        Keys("bad/name")


# --- runtimes on an in-memory bus ---------------------------------------------------------------


class Bus:
    """Delivers puts between AgentRuntimes in FIFO order; timers fire only when asked."""

    def __init__(self, keys: Keys) -> None:
        self.keys = keys
        self.rts: dict[int, AgentRuntime] = {}
        self.queue: list[tuple[str, bytes]] = []
        self.timers: dict[tuple[int, object], float] = {}
        self.reports: list[dict] = []
        self.dead: set[int] = set()
        self.clock = itertools.count()

    def add(self, data: AgentData) -> AgentRuntime:
        aid = data.agent
        rt = AgentRuntime(
            data, self.keys, 1, put=self.queue_put, set_timer=lambda t, d, a=aid: self.timers.__setitem__((a, t), d),
            cancel_timer=lambda t, a=aid: self.timers.pop((a, t), None), clock=lambda: float(next(self.clock)),
        )
        self.rts[aid] = rt
        return rt

    def queue_put(self, key: str, payload: bytes) -> None:
        self.queue.append((key, payload))

    def pump(self, limit: int = 1_000_000) -> None:
        n = 0
        while self.queue and n < limit:
            key, payload = self.queue.pop(0)
            n += 1
            parts = key.split("/")
            if parts[2] == "report":
                env = open_envelope(payload, self.keys.swarm)
                self.reports.append(msgpack.unpackb(env.body, strict_map_key=False))
            elif parts[2] == "epos":
                to = int(parts[3])
                if to not in self.dead:
                    self.rts[to].on_payload("epos", key, payload)
            elif parts[2] == "ctl":
                for a, rt in self.rts.items():
                    if a not in self.dead:
                        rt.on_payload("ctl", key, payload)

    def liveliness(self, agent: int, deleted: bool) -> None:
        for a, rt in self.rts.items():
            if a not in self.dead:
                rt.on_liveliness(self.keys.alive(str(agent), 1), deleted)

    def fire_timers(self) -> None:
        for (a, token) in list(self.timers):
            if a not in self.dead:
                self.timers.pop((a, token), None)
                self.rts[a].on_timer(token)

    def ctl(self, body: dict, run: int) -> None:
        env = Envelope(self.keys.swarm, Kind.CTL, CTL_SENDER, 0, run, 0, "", -1, pack_map(body))
        self.queue_put(self.keys.ctl, env.encode())


def _run_body(cfg: EposConfig, run: int = 0) -> dict:
    return {"cmd": "run", "run": run, "epos": {
        "global_cost": cfg.global_cost, "local_cost": cfg.local_cost, "alpha": 0.0, "beta": 0.0,
        "iterations": cfg.iterations, "children": cfg.children, "seed": cfg.seed, "timeout": 1.0}}


@pytest.fixture
def dataset(tmp_path):
    return write_synthetic_dataset(tmp_path / "ds", agents=9, plans=12, dim=48, ones=5, seed=4)


def _bus(dataset, n=9) -> Bus:
    bus = Bus(Keys("mem"))
    for a in range(n):
        bus.add(AgentData.from_dataset(dataset, a))
    for a in range(n):
        bus.liveliness(a, deleted=False)
    bus.pump()  # the view reports
    bus.reports.clear()
    return bus


def test_in_memory_runtimes_select_what_the_engine_selects(dataset):
    # GIVEN nine runtimes that see each other alive
    cfg = EposConfig(iterations=12, seed=2)
    bus = _bus(dataset)
    # WHEN a run is triggered and every message is delivered
    bus.ctl(_run_body(cfg), 0)
    bus.pump()
    # THEN each agent's selections are the in-process engine's
    ref = run_cores(read_dataset(dataset).problem(), cfg)
    done = {r["agent"]: r for r in bus.reports if r["ev"] == "done"}
    assert len(done) == 9
    for a, d in done.items():
        assert [d["selected"][str(i)] for i in range(12)] == [s[a] for s in ref.selected]
    costs = [r["global_cost"] for r in bus.reports if r["ev"] == "iteration"]
    assert costs == ref.global_cost
    assert sum(d["meter"]["messages"] for d in done.values()) == 2 * (9 - 1) * 12


@pytest.mark.parametrize("victim", [8, 3, 0])  # the root, an inner node, a leaf
def test_survivors_agree_on_a_view_and_finish(dataset, victim):
    cfg = EposConfig(iterations=10, seed=1)
    bus = _bus(dataset)
    bus.ctl(_run_body(cfg), 0)
    bus.pump(limit=40)  # part-way into the run
    # WHEN the victim dies and the survivors learn it from liveliness (one by one, the
    # DELETE repeated) while messages are still in flight
    bus.dead.add(victim)
    for a in sorted(set(bus.rts) - {victim}):
        bus.rts[a].on_liveliness(bus.keys.alive(str(victim), 1), True)
        bus.pump(limit=3)
        bus.rts[a].on_liveliness(bus.keys.alive(str(victim), 1), True)
    for _ in range(20):
        bus.pump()
        bus.fire_timers()
    # THEN all eight finish in the same view, with the same epoch
    done = {r["agent"]: r for r in bus.reports if r["ev"] == "done"}
    assert set(done) == set(range(9)) - {victim}
    assert {d["epoch"] for d in done.values()} == {1}
    assert len({d["digest"] for d in done.values()}) == 1
    resumes = [r for r in bus.reports if r["ev"] == "resume"]
    assert resumes and {r["iteration"] for r in resumes} == {resumes[0]["iteration"]}
    costs = [r["global_cost"] for r in bus.reports if r["ev"] == "iteration"]
    assert np.all(np.isfinite(costs))


def test_warm_repair_keeps_the_survivors_selections(dataset):
    cfg = EposConfig(iterations=10, seed=1)
    bus = _bus(dataset)
    bus.ctl(_run_body(cfg), 0)  # warm repairs are the default
    bus.pump(limit=60)
    bus.dead.add(2)
    for a in sorted(set(bus.rts) - {2}):
        bus.rts[a].on_liveliness(bus.keys.alive("2", 1), True)
    for _ in range(20):
        bus.pump()
        bus.fire_timers()
    done = {r["agent"]: r for r in bus.reports if r["ev"] == "done"}
    assert set(done) == set(range(9)) - {2}
    resumes = {r["agent"]: r for r in bus.reports if r["ev"] == "resume"}
    assert set(resumes) == set(done)
    # the first iteration of the repaired view re-aggregates; nobody re-selects
    for a, d in done.items():
        r = resumes[a]
        assert d["selected"][str(r["iteration"])] == r["plan"], a


def test_minority_does_not_carry_on_alone(dataset):
    cfg = EposConfig(iterations=10, seed=1)
    bus = _bus(dataset, n=5)
    bus.ctl(_run_body(cfg), 0)
    bus.pump(limit=10)
    # Agent 0 is cut off: it sees everybody else leave.
    for a in range(1, 5):
        bus.rts[0].on_liveliness(bus.keys.alive(str(a), 1), True)
    assert bus.rts[0].state.isolated
    bus.pump()
    assert any(r["ev"] == "isolated" and r["agent"] == 0 for r in bus.reports)


# --- a departure at a run's start: every agent that starts the run agrees on its view -----------------


def _start(rt: AgentRuntime, cfg: EposConfig, run: int = 0) -> None:
    rt.start_run(run, replace(cfg, timeout=1.0))


def _race(dataset, cfg: EposConfig, before: list[int], after: list[int], victim: int = 4) -> Bus:
    """`before` start the run with the victim still in it, then it leaves; `after` learn of the
    departure first and start the run without it; then `before` learn of it too."""
    bus = _bus(dataset, n=victim + 1)
    for a in before:
        _start(bus.rts[a], cfg)
    bus.pump(limit=5)  # some of the first view's traffic is in flight
    bus.dead.add(victim)
    for a in after:
        bus.rts[a].on_liveliness(bus.keys.alive(str(victim), 1), True)
        _start(bus.rts[a], cfg)
    bus.pump(limit=5)
    for a in before:
        bus.rts[a].on_liveliness(bus.keys.alive(str(victim), 1), True)
    for _ in range(30):
        bus.pump()
        bus.fire_timers()
    return bus


def _done(bus: Bus) -> dict[int, dict]:
    return {r["agent"]: r for r in bus.reports if r["ev"] == "done"}


@pytest.mark.parametrize(("before", "after"), [
    ([0, 1], [2, 3]),  # the root (3) starts after the departure: it answers the late SYNCs at once
    ([2, 3], [0, 1]),  # the root starts before and repairs: it asks the members that never SYNC
    ([1, 3], [0, 2]),
])
def test_agents_that_start_a_run_on_either_side_of_a_departure_agree_on_its_view(dataset, before, after):
    # GIVEN five agents, of which agent 4 leaves just as the run starts: some start it before, some after
    cfg = EposConfig(iterations=6, seed=3)
    bus = _race(dataset, cfg, before, after)
    # THEN all four finish, in one view with one epoch (one member set has one epoch everywhere)
    done = _done(bus)
    assert set(done) == {0, 1, 2, 3}
    four = bus.rts[0].epoch_of((0, 1, 2, 3))
    assert four == bus.rts[0].epoch_of(range(5)) + 1
    assert {d["epoch"] for d in done.values()} == {four} and len({d["digest"] for d in done.values()}) == 1
    assert {d["iterations"] for d in done.values()} == {cfg.iterations}
    # AND the repair cost only the iterations of the first view: the repaired ones resumed at 0
    assert {r["iteration"] for r in bus.reports if r["ev"] == "resume"} == {0}
    assert {r["agent"] for r in bus.reports if r["ev"] == "resume"} >= set(before)


def test_a_run_started_after_a_departure_is_a_fresh_run_at_the_next_epoch(dataset):
    # GIVEN agent 4 gone before anyone starts: nobody repairs, and the run is the 4-agent run
    cfg = EposConfig(iterations=6, seed=3)
    bus = _race(dataset, cfg, [], [0, 1, 2, 3])
    done = _done(bus)
    assert set(done) == {0, 1, 2, 3} and {d["epoch"] for d in done.values()} == {bus.rts[0].epoch_of(range(4))}
    assert not [r for r in bus.reports if r["ev"] in ("detect", "resume")]
    assert sum(d["meter"]["messages"] for d in done.values()) == 2 * (4 - 1) * cfg.iterations


def test_eligible_drones_leave_for_good_and_a_return_does_not_put_them_back(dataset):
    # GIVEN a runtime whose runs are narrowed to the episode's drones (a flying drone's)
    bus = _bus(dataset, n=5)
    rt = bus.rts[0]
    rt.eligible = {0, 1, 2, 3, 4}
    assert rt.run_members() == (0, 1, 2, 3, 4)
    # WHEN drone 3 leaves and comes back (its lease ran out, then it thawed)
    rt.on_liveliness(bus.keys.alive("3", 1), True)
    rt.on_liveliness(bus.keys.alive("3", 2), False)
    # THEN it takes no part in this runtime's runs until the eligible drones are set again
    assert "3" in rt.membership and rt.run_members() == (0, 1, 2, 4)
    rt.eligible = None
    assert rt.run_members() == (0, 1, 2, 3, 4)


# --- senders: their own keys, their current lifetime, bounded held bytes (issue 12) ------------


def _epos_env(bus: Bus, sender: int, incarnation: int, run: int, body: bytes = b"") -> bytes:
    return Envelope(bus.keys.swarm, Kind.EPOS, str(sender), incarnation, run, 0, "", 0, body).encode()


def test_a_message_counts_only_on_its_senders_key_and_in_its_lifetime(dataset):
    bus = _bus(dataset, n=3)
    rt = bus.rts[0]
    keys = bus.keys
    # agent 2 speaking on agent 1's key
    rt.on_payload("epos", keys.epos("0", "up", "1"), _epos_env(bus, 2, 1, 5))
    assert rt.meter.rejected["sender-mismatch"] == 1
    # agent 1 is now in its second lifetime: its first one's messages are replays
    rt.on_liveliness(keys.alive("1", 2), False)
    rt.on_payload("epos", keys.epos("0", "up", "1"), _epos_env(bus, 1, 1, 5))
    assert rt.meter.rejected["stale-incarnation"] == 1
    # a lifetime not yet seen in liveliness is held, then judged once its token comes
    rt.on_payload("epos", keys.epos("0", "up", "1"), _epos_env(bus, 1, 3, 5))
    assert rt.held_bytes == 0 and len(rt._held) == 1
    rt.on_liveliness(keys.alive("1", 3), False)
    assert len(rt._held) == 1 and rt._held[0].incarnation == 3  # run 5 is still ahead: held as a later run
    rt.on_liveliness(keys.alive("1", 4), False)
    assert rt._held == [] and rt.meter.rejected["stale-incarnation"] == 2


def test_liveliness_of_an_id_outside_the_swarm_is_ignored(dataset):
    bus = _bus(dataset, n=3)
    rt = bus.rts[0]
    rt.on_liveliness(bus.keys.alive("99", 1), False)
    assert "99" not in rt.membership and rt.meter.rejected["unknown-agent"] == 1
    assert rt.run_members() == (0, 1, 2)


def test_held_messages_are_bounded_in_bytes_as_well_as_in_count(dataset):
    from dorl_runtime.agent.runtime import MAX_HELD, MAX_HELD_BYTES

    bus = _bus(dataset, n=3)
    rt = bus.rts[0]
    body = b"\x00" * (512 << 10)
    n = 2 * MAX_HELD_BYTES // len(body)
    assert n < MAX_HELD  # the count bound alone would keep them all
    for i in range(n):
        rt.on_payload("epos", bus.keys.epos("0", "up", "1"), _epos_env(bus, 1, 1, 100 + i, body))
    assert rt.held_bytes <= MAX_HELD_BYTES
    assert rt.meter.rejected["held-overflow"] == n - MAX_HELD_BYTES // len(body)
    assert [e.run for e in rt._held][-1] == 100 + n - 1  # the oldest went first


def test_the_vector_memories_change_no_byte_on_the_wire(dataset):
    # GIVEN two in-memory swarms over the same data, one whose runtimes remember the vectors they
    # sent and received (as agents do), one whose runtimes encode and decode every vector afresh
    from dorl_runtime.epos import wire

    class Afresh(wire.Encoder):
        def vector(self, slot, v):
            return wire.encode_vector(v)

    cfg = EposConfig(iterations=12, seed=2)
    sent = {}
    for name in ("memory", "afresh"):
        bus = _bus(dataset)
        if name == "afresh":
            for rt in bus.rts.values():
                rt.encoder, rt.decoder = Afresh(), wire.Decoder(entries=0)
        log = sent[name] = []
        put = bus.queue_put
        bus.queue_put = lambda key, payload, put=put, log=log: (log.append((key, payload)), put(key, payload))
        for rt in bus.rts.values():
            rt._put = bus.queue_put
        # WHEN each runs twice
        for run in range(2):
            bus.ctl(_run_body(cfg, run), run)
            bus.pump()
        hits = sum(rt.encoder.hits + rt.decoder.hits for rt in bus.rts.values())
        assert (hits > 0) == (name == "memory")
    # THEN they put the same bytes on the same keys, in the same order
    epos = {name: [(k, p) for k, p in log if "/epos/" in k] for name, log in sent.items()}
    assert len(epos["memory"]) == 2 * 2 * (9 - 1) * 12
    assert epos["memory"] == epos["afresh"]


def test_a_view_digest_is_its_members_digest():
    from dorl_runtime.agent.membership import View

    v = View(3, 1, (0, 2, 10))
    assert v.digest == digest((10, 0, 2)) and v.without({"2"}).digest == digest((0, 2, 10))
    assert v == View(3, 1, (0, 2, 10)) and "digest" not in repr(v)


def test_timer_keys_hash_as_their_fields_do():
    from dorl_runtime.epos.messages import Phase, TimerKey

    a, b = TimerKey(2, 5, Phase.WAIT_UP), TimerKey(2, 5, Phase.WAIT_UP)
    assert a == b and hash(a) == hash(b) and {("core", 1, a): 1}[("core", 1, b)] == 1
    assert a != TimerKey(2, 5, Phase.WAIT_DOWN) and a != TimerKey(2, 6, Phase.WAIT_UP)
    assert len({TimerKey(e, i, p) for e in range(3) for i in range(3) for p in Phase}) == 3 * 3 * len(Phase)
