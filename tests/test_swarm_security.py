"""Roles that cannot be impersonated (issue 12, items 7-11), against a real swarm: a `dorl router`
enforcing the swarm's roles (agent/roles.py) and agent processes over Zenoh on loopback.

The attacker holds one agent's password — a peer that has the swarm's credentials as far as any
one process has them. It tries what the issue saw work with the shared password: stopping every
agent, commanding a run far ahead, reporting for another agent, speaking for another agent,
spoofing liveliness, replaying an earlier lifetime's messages, and flooding an agent's held
buffer. An operator session (the orchestrator's rights: it may read everything) watches what
the router let through.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import threading
import time

import pytest
from cli_helpers import running_swarm

from dorl_runtime.agent.commands import CTL_SENDER
from dorl_runtime.agent.envelope import MAX_PAYLOAD, Envelope, Kind, open_envelope, pack_map
from dorl_runtime.agent.roles import ORCHESTRATOR, access_control, agent_user, role_of, swarm_users
from dorl_runtime.agent.runtime import MAX_HELD_BYTES
from dorl_runtime.agent.zconf import ZenohOptions, open_session
from dorl_runtime.epos import wire
from dorl_runtime.epos.problem import EposConfig
from dorl_runtime.swarm.children import dorl_command
from dorl_runtime.swarm.orchestrator import Swarm
from dorl_runtime.swarm.synthetic import write_synthetic_dataset

pytestmark = [pytest.mark.timeout(240), pytest.mark.xdist_group("swarm")]

AGENTS = 5
CFG = EposConfig(iterations=15, seed=5, timeout=1.0)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("sec") / "ds", agents=AGENTS, plans=8, dim=64, ones=5, seed=9)


@pytest.fixture(scope="module")
def reference(dataset):
    res = subprocess.run(
        dorl_command("epos", "run", "--dataset", str(dataset), "--json", "--iterations", str(CFG.iterations),
                     "--seed", str(CFG.seed)),
        capture_output=True, text=True, timeout=120, check=True,
    )
    return json.loads(res.stdout)


@pytest.fixture(scope="module")
def swarm(dataset):
    yield from running_swarm(dataset, AGENTS, CFG)


def _session(sw: Swarm, user: str):
    return open_session(ZenohOptions(mode="client", connect=(f"unixsock-stream/{sw.socket_path}",),
                                     credentials=sw.processes.credentials_for(user)))


class _Watcher:
    """The operator's view: every sample the router delivers under the swarm's prefix."""

    def __init__(self, session, prefix: str) -> None:
        self.keys: list[str] = []
        self.samples: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(f"{prefix}/**", self._on)

    def _on(self, sample) -> None:
        with self._lock:
            self.samples.append((str(sample.key_expr), bytes(sample.payload.to_bytes())))

    def seen(self, key: str) -> bool:
        with self._lock:
            return any(k == key for k, _ in self.samples)

    def close(self) -> None:
        self._sub.undeclare()


def _wait(cond, timeout: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)  # polling a condition that another thread fills, bounded by the deadline
    return cond()


def _alive_tokens(session, prefix: str) -> set[str]:
    return {str(r.ok.key_expr) for r in session.liveliness().get(f"{prefix}/alive/**", timeout=2.0) if r.ok is not None}


def test_the_acl_names_every_role_and_denies_by_default():
    acl = access_control("s1", swarm_users([0, 1], routers=["b"]) + ["operator"])
    assert acl["default_permission"] == "deny"
    subjects = {s["id"]: s["usernames"] for s in acl["subjects"]}
    assert subjects["agent-0"] == ["agent-0"] and subjects["agent-1"] == ["agent-1"]
    assert set(subjects["role-orchestrator"]) == {"orchestrator", "operator"}
    assert subjects["role-router"] == ["router-b"]
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["agent-1-put"]["key_exprs"] == ["dorl/s1/epos/*/*/1", "dorl/s1/share/1", "dorl/s1/report/1",
                                                 "dorl/s1/learn/transition/1"]
    assert rules["agent-1-token"]["key_exprs"] == ["dorl/s1/alive/1/*"]
    # only the orchestrator's role may put on ctl
    ctl_writers = {r["id"] for r in acl["rules"] if "put" in r["messages"] and "ingress" in r["flows"]
                   and any(k in ("dorl/s1/ctl", "dorl/s1/**") for k in r["key_exprs"])}
    assert ctl_writers == {"orchestrator", "router"}
    assert (role_of("agent-12"), role_of("world"), role_of("router-x"), role_of("dorl")) == (
        "agent", "world", "router", ORCHESTRATOR)


def test_a_peer_with_one_agents_password_cannot_command_report_or_speak_for_others(swarm, reference):
    sw, loop = swarm
    first = loop.run_until_complete(sw.run())
    assert first.completed
    keys = sw.keys
    with _session(sw, ORCHESTRATOR) as op, _session(sw, agent_user(1)) as attacker:
        watch = _Watcher(op, keys.prefix)
        # the watcher's subscription reaches the router asynchronously: probe until it delivers
        probe = keys.epos("2", "up", "1")
        assert _wait(lambda: attacker.put(probe, b"probe") or watch.seen(probe))
        # GIVEN a peer logged in as agent 1
        stop = Envelope(keys.swarm, Kind.CTL, CTL_SENDER, 0, -1, 0, "", -1, pack_map({"cmd": "stop"})).encode()
        far = Envelope(keys.swarm, Kind.CTL, CTL_SENDER, 0, 10**6, 0, "", -1,
                       pack_map({"cmd": "run", "run": 10**6})).encode()
        forged_done = Envelope(keys.swarm, Kind.REPORT, "0", 10**15, 0, 0, "", -1,
                               pack_map({"ev": "done", "agent": 0, "run": 0, "plan": 0, "cost": 0.0})).encode()
        as_two = Envelope(keys.swarm, Kind.EPOS, "2", 1, 10**5, 0, "", 0, b"").encode()
        # WHEN it stops every agent, commands run 10^6, reports as agent 0, speaks as agent 2 on
        # agent 2's key and on its own, and declares a phantom and a newer incarnation of agent 0
        attacker.put(keys.ctl, stop)
        attacker.put(keys.ctl, far)
        attacker.put(keys.report("0"), forged_done)
        attacker.put(keys.epos("0", "up", "2"), as_two)
        attacker.put(keys.epos("0", "up", "1"), as_two)  # its own key, claiming to be agent 2
        phantom = attacker.liveliness().declare_token(keys.alive("99", 1))
        usurper = attacker.liveliness().declare_token(keys.alive("0", 10**15))
        try:
            # THEN the router passed only what agent 1 may write: its own epos key
            assert _wait(lambda: watch.seen(keys.epos("0", "up", "1")))
            for denied in (keys.ctl, keys.report("0"), keys.epos("0", "up", "2")):
                assert not watch.seen(denied), denied
            tokens = _alive_tokens(op, keys.prefix)
            assert keys.alive("99", 1) not in tokens and keys.alive("0", 10**15) not in tokens
            assert {t.rsplit("/", 2)[1] for t in tokens} == {str(a) for a in range(AGENTS)}
            # and the swarm still runs, with every agent, what `dorl epos run` selects
            after = loop.run_until_complete(sw.run())
        finally:
            phantom.undeclare()
            usurper.undeclare()
            watch.close()
    assert after.completed and after.survivors == list(range(AGENTS))
    assert after.selected == [list(x) for x in reference["selected"]]
    assert sw.observer.refused == {}  # no forged report ever reached the orchestrator
    assert all(c.alive() for c in sw.children.all())  # nobody was stopped


def test_replays_of_an_earlier_lifetime_are_refused(swarm, reference):
    sw, loop = swarm
    keys = sw.keys
    with _session(sw, ORCHESTRATOR) as op:
        # GIVEN agent 2's EPOS messages of one run, recorded (once the subscription delivers)
        watch = _Watcher(op, f"{keys.prefix}/epos")
        with _session(sw, agent_user(2)) as probe_session:
            probe = keys.epos("0", "up", "2")
            assert _wait(lambda: probe_session.put(probe, b"probe") or watch.seen(probe))
        try:
            rec = loop.run_until_complete(sw.run())
        finally:
            watch.close()
    assert rec.completed
    recorded = [(k, p) for k, p in watch.samples if k.endswith("/2") and p != b"probe"]
    assert recorded
    # WHEN agent 2 is killed and restarted (a new lifetime) ...
    old = sw.processes.agent(2)
    old.signal(signal.SIGKILL)
    old.proc.wait(10)
    sw.processes.spawn_agent(2)
    loop.run_until_complete(sw.wait_formed(list(range(AGENTS)), 60, fresh=True))
    nxt = loop.run_until_complete(sw.next_free_run())
    # ... and its old lifetime's messages are put again, renumbered for the next runs (held
    # for a run not yet started is what the issue saw them used as)
    replays = []
    for key, payload in recorded:
        env = open_envelope(payload, keys.swarm)
        for run in (nxt, nxt + 1):
            body = wire.encode(dataclasses.replace(wire.decode(env.body), run=run))
            replays.append((key, dataclasses.replace(env, run=run, body=body).encode()))
    with _session(sw, agent_user(2)) as replayer:
        done = threading.Event()

        def replay_until_done():
            # again and again while the run lasts: a run's report counts what was refused during it.
            # A pass every 20 ms, not a tight loop: a flood from a thread of this process starved a
            # drone past its lease on 2 loaded cores (that is the byte budgets' test, not this one)
            while not done.is_set():
                for key, payload in replays:
                    replayer.put(key, payload)
                done.wait(0.02)

        t = threading.Thread(target=replay_until_done, daemon=True)
        t.start()
        try:
            report = loop.run_until_complete(sw.run(nxt))
        finally:
            done.set()
            t.join(30)
    # THEN the run selects what it would have, and the agents refused the old lifetime
    assert report.completed and report.survivors == list(range(AGENTS))
    assert report.selected == [list(x) for x in reference["selected"]]
    assert report.rejected.get("stale-incarnation", 0) > 0, report.rejected


def _rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise AssertionError(f"no VmRSS for {pid}")


def test_an_agents_held_messages_are_bounded_in_bytes(swarm, reference):
    sw, loop = swarm
    keys = sw.keys
    victim = sw.processes.agent(0)
    inc = sw.observer.incarnations[1]
    # GIVEN 300 valid envelopes of almost 1 MiB each from agent 1, for a run far ahead
    body = b"\x00" * (MAX_PAYLOAD - 4096)
    floods = 300
    before = _rss_kb(victim.pid)
    with _session(sw, agent_user(1)) as flooder:
        for i in range(floods):
            env = Envelope(keys.swarm, Kind.EPOS, "1", inc, 10**6 + i, 0, "", 0, body)
            flooder.put(keys.epos("0", "up", "1"), env.encode())
        # WHEN they have all arrived (the agent logs the first overflows)
        log = sw.children.log_dir
        assert _wait(lambda: "held-overflow" in open(f"{log}/agent-0.log", errors="replace").read(), 60)
        peak = _rss_kb(victim.pid)
    # THEN agent 0 grew by its held bound and its inbox's, not by the 300 MB it was sent
    grown_mb = (peak - before) / 1024
    assert grown_mb < (MAX_HELD_BYTES >> 20) + 32 + 24, f"agent 0 grew {grown_mb:.0f} MB"
    report = loop.run_until_complete(sw.run())
    assert report.completed and report.selected == [list(x) for x in reference["selected"]]
