"""Views that heal: an agent whose link lapsed mid-run (frozen, starved, a stalled router) sees
everybody leave and is isolated; once the others are back in the same lifetime it re-forms its
view, and every agent ends the run in one view instead of refusing the others' traffic for good
(view_agreement.py, "Healing").

First with runtimes on an in-memory bus (every interleaving chosen, no clock), then with real
processes: a router stopped past the lease while a run is in flight, and an agent stopped past it.
"""

from __future__ import annotations

import asyncio
import itertools

import msgpack
import pytest

from dorl_runtime.agent.commands import CTL_SENDER
from dorl_runtime.agent.envelope import Envelope, Kind, open_envelope, pack_map
from dorl_runtime.agent.keys import Keys
from dorl_runtime.agent.membership import digest
from dorl_runtime.agent.runtime import AgentData, AgentRuntime
from dorl_runtime.epos.problem import EposConfig
from dorl_runtime.swarm.observer import next_within
from dorl_runtime.swarm.orchestrator import Swarm
from dorl_runtime.swarm.spec import SwarmSpec
from dorl_runtime.swarm.synthetic import write_synthetic_dataset

pytestmark = pytest.mark.timeout(240)
N = 5  # in memory: the root is 4


class Bus:
    """Delivers puts between runtimes in FIFO order; liveliness and timers only when told."""

    def __init__(self, dataset, n: int) -> None:
        self.keys = Keys("mem")
        self.queue: list[tuple[str, bytes]] = []
        self.timers: dict[tuple[int, object], float] = {}
        self.reports: list[dict] = []
        self.dead: set[int] = set()
        clock = itertools.count()
        self.rts = {a: AgentRuntime(
            AgentData.from_dataset(dataset, a), self.keys, 1, put=self._put,
            set_timer=lambda t, d, a=a: self.timers.__setitem__((a, t), d),
            cancel_timer=lambda t, a=a: self.timers.pop((a, t), None), clock=lambda: float(next(clock)),
        ) for a in range(n)}
        for a in self.rts:
            self.alive(a, everyone=True)
        self.pump()
        self.reports.clear()

    def _put(self, key: str, payload: bytes) -> None:
        self.queue.append((key, payload))

    def pump(self, limit: int = 1_000_000) -> None:
        for _ in range(limit):
            if not self.queue:
                return
            key, payload = self.queue.pop(0)
            parts = key.split("/")
            if parts[2] == "report":
                self.reports.append(msgpack.unpackb(open_envelope(payload, self.keys.swarm).body, strict_map_key=False))
            elif parts[2] == "epos" and int(parts[3]) not in self.dead:
                self.rts[int(parts[3])].on_payload("epos", key, payload)
            elif parts[2] == "ctl":
                for a, rt in self.rts.items():
                    if a not in self.dead:
                        rt.on_payload("ctl", key, payload)

    def alive(self, agent: int, *, to=(), everyone: bool = False, gone: bool = False, incarnation: int = 1) -> None:
        """Agent `agent`'s token appears (or, `gone`, disappears) at the runtimes `to`."""
        for a in (self.rts if everyone else to):
            if a not in self.dead:
                self.rts[a].on_liveliness(self.keys.alive(str(agent), incarnation), gone)

    def cut_off(self, agent: int) -> None:
        """`agent`'s link lapses: it sees every other token go."""
        for other in self.rts:
            if other != agent:
                self.alive(other, to=[agent], gone=True)

    def run(self, cfg: EposConfig, run: int = 0) -> None:
        body = {"cmd": "run", "run": run, "epos": {
            "global_cost": cfg.global_cost, "local_cost": cfg.local_cost, "alpha": 0.0, "beta": 0.0,
            "iterations": cfg.iterations, "children": cfg.children, "seed": cfg.seed, "timeout": 1.0}}
        env = Envelope(self.keys.swarm, Kind.CTL, CTL_SENDER, 0, run, 0, "", -1, pack_map(body))
        self._put(self.keys.ctl, env.encode())

    def settle(self, rounds: int = 40, *, but: tuple[str, ...] = ()) -> None:
        """Deliver everything and fire every timer (`but` those kinds: their time has not come)."""
        for _ in range(rounds):
            self.pump()
            for a, token in list(self.timers):
                if a not in self.dead and token[0] not in but and self.timers.pop((a, token), None) is not None:
                    self.rts[a].on_timer(token)
        self.pump()

    def done(self) -> dict[int, dict]:
        return {r["agent"]: r for r in self.reports if r["ev"] == "done"}


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("heal") / "ds", agents=N, plans=12, dim=48, ones=5, seed=4)


CFG = EposConfig(iterations=8, seed=1)


def _finished_in_one_view(bus: Bus, members: set[int]) -> dict[int, dict]:
    done = bus.done()
    root = [d for d in done.values() if "members" in d]
    assert len(root) == 1 and set(root[0]["members"]) == members, (sorted(done), root)
    assert set(done) >= members
    assert len({(done[a]["epoch"], done[a]["digest"]) for a in members}) == 1
    assert all(done[a]["iterations"] == CFG.iterations for a in members)
    return done


def _everyone_cut_off_mid_run(dataset) -> Bus:
    """A run part-way, then every agent's link lapsed (the router stalled past the lease)."""
    bus = Bus(dataset, N)
    bus.run(CFG)
    bus.pump(limit=30)
    for a in bus.rts:
        bus.cut_off(a)
    return bus


@pytest.mark.starts_no_swarm
def test_everyone_cut_off_at_once_heals_into_the_view_it_ran_in(small):
    # GIVEN a run part-way, and the router stalled past the lease: every agent sees all the
    # others leave (each isolated, epoch N-1 alone), then every token comes back
    bus = _everyone_cut_off_mid_run(small)
    assert all(rt.state.isolated for rt in bus.rts.values())
    for a in bus.rts:
        for other in bus.rts:
            if other != a:
                bus.alive(other, to=[a])
    bus.settle()
    # THEN the run finishes with all five, in the view it started in (no repair: epoch 0)
    done = _finished_in_one_view(bus, set(range(N)))
    assert {done[a]["epoch"] for a in done} == {0}
    assert {r["agent"] for r in bus.reports if r["ev"] == "healed"} == set(range(N))


@pytest.mark.starts_no_swarm
@pytest.mark.parametrize("victim", [4, 1])  # the root, a leaf
def test_an_agent_cut_off_alone_while_the_others_never_saw_it_go_heals(small, victim):
    # GIVEN one agent that saw everybody leave while the others kept it (the benchmark's agent 0
    # "alone at epoch 15", refusing everyone's epoch-0 messages)
    bus = Bus(small, N)
    bus.run(CFG)
    bus.pump(limit=25)
    bus.cut_off(victim)
    bus.settle(rounds=3)
    assert bus.rts[victim].state.isolated and not bus.done()
    # WHEN the tokens come back one by one within the heal wait, the others' traffic (refused
    # until then) resent meanwhile
    for a in bus.rts:
        if a != victim:
            bus.alive(a, to=[victim])
            bus.settle(rounds=1, but=("heal",))
    bus.settle()
    # THEN everybody finishes the run, with the victim, in the start view
    done = _finished_in_one_view(bus, set(range(N)))
    assert {d["epoch"] for d in done.values()} == {0}


@pytest.mark.starts_no_swarm
def test_agents_that_heal_into_different_views_end_in_one(small):
    # GIVEN everyone cut off; agents 0 and 1 get every token back, agents 2, 3 and 4 all but
    # agent 1's before their heal wait runs out (so they re-form a view without it)
    bus = _everyone_cut_off_mid_run(small)
    for a in bus.rts:
        for other in bus.rts:
            if other != a and (a < 2 or other != 1):
                bus.alive(other, to=[a])
    bus.settle()
    # THEN every agent but 1 finishes in one view (1's absence at 2, 3, 4 outlived the heal:
    # it is out of this run), and 0, which healed into the full view, was brought into it
    done = _finished_in_one_view(bus, {0, 2, 3, 4})
    assert 1 not in done
    assert bus.rts[0].epoch_of((0, 2, 3, 4)) == done[0]["epoch"]
    # AND once agent 1's token reaches them too, the next run has everyone
    for a in (2, 3, 4):
        bus.alive(1, to=[a])
    bus.reports.clear()
    bus.run(CFG, run=1)
    bus.settle()
    _finished_in_one_view(bus, set(range(N)))


@pytest.mark.starts_no_swarm
def test_agents_that_heal_apart_widen_when_the_late_token_comes(small):
    # GIVEN the same split, but agent 1's token reaches 2, 3 and 4 while their re-formed view
    # is still being agreed (agent 1 itself, fully healed, sends no SYNC for it)
    bus = _everyone_cut_off_mid_run(small)
    for a in (2, 3, 4):
        for other in bus.rts:
            if other not in (a, 1):
                bus.alive(other, to=[a])
    for a, token in [k for k in bus.timers if k[1][0] == "heal"]:
        bus.timers.pop((a, token))
        bus.rts[a].on_timer(token)  # 2, 3 and 4 heal into {0, 2, 3, 4}
    for a in (0, 1):
        for other in bus.rts:
            if other != a:
                bus.alive(other, to=[a])
    for a in (2, 3, 4):
        bus.alive(1, to=[a])
    bus.settle()
    # THEN one view: all five (2, 3 and 4 widened back) or, had the smaller view been agreed
    # first, the four; never two views
    done = bus.done()
    root = [d for d in done.values() if "members" in d]
    assert len(root) == 1
    _finished_in_one_view(bus, set(root[0]["members"]))
    assert set(root[0]["members"]) >= {0, 2, 3, 4}


@pytest.mark.starts_no_swarm
def test_a_restarted_member_is_not_taken_back_into_the_run(small):
    # GIVEN everyone cut off, and agent 2 restarted meanwhile: its token comes back with a new
    # incarnation (its old process, with its share of the run, is gone)
    bus = _everyone_cut_off_mid_run(small)
    bus.dead.add(2)
    bus.alive(2, everyone=True, gone=True)
    for a in bus.rts:
        for other in bus.rts:
            if other != a:
                bus.alive(other, to=[a], incarnation=2 if other == 2 else 1)
    bus.settle()
    # THEN the four survivors heal into a view without it (agreed by SYNC/RESUME) and finish
    done = _finished_in_one_view(bus, {0, 1, 3, 4})
    assert done[0]["epoch"] == bus.rts[0].epoch_of((0, 1, 3, 4))
    assert any(r["ev"] == "resume" for r in bus.reports)


@pytest.mark.starts_no_swarm
def test_a_minority_that_comes_back_stays_isolated(small):
    # GIVEN agent 0 cut off, and only one other token back: no majority, no carrying on
    bus = Bus(small, N)
    bus.run(CFG)
    bus.pump(limit=20)
    bus.cut_off(0)
    bus.alive(1, to=[0])
    bus.settle(rounds=5)
    assert bus.rts[0].state.isolated
    assert not [r for r in bus.reports if r["ev"] == "healed"]


@pytest.mark.starts_no_swarm
def test_an_agent_that_started_short_of_the_others_starts_over_with_them(small):
    # GIVEN agent 3's link lapsing just before the run command: it saw 4 leave, its token not
    # back yet, and starts the run without it; the others, who never saw 3 go, start with all five
    bus = Bus(small, N)
    bus.alive(4, to=[3], gone=True)
    cfg = EposConfig(iterations=CFG.iterations, seed=CFG.seed, timeout=1.0)
    bus.rts[3].start_run(0, cfg)
    assert bus.rts[3].state.view.members == (0, 1, 2, 3)
    for a in (0, 1, 2, 4):
        bus.rts[a].start_run(0, cfg)
    bus.settle(rounds=2)
    assert not bus.done()  # 3 refuses its children's messages of the five's view as stale
    # WHEN 4's token reaches it
    bus.alive(4, to=[3])
    bus.settle()
    # THEN it starts the run over in the five's view (no iteration could run without it), and
    # all five finish in it
    done = _finished_in_one_view(bus, set(range(N)))
    assert {d["epoch"] for d in done.values()} == {0}
    # AND an agent that was away when the others started (here 4, seen gone by everyone else)
    # is not taken in that way: its view of everyone stays its own, the others' run goes on
    bus = Bus(small, N)
    for a in (0, 1, 2, 3):
        bus.alive(4, to=[a], gone=True)
        bus.rts[a].start_run(0, cfg)
    bus.rts[4].start_run(0, cfg)
    for a in (0, 1, 2, 3):
        bus.alive(4, to=[a])
    bus.settle()
    _finished_in_one_view(bus, {0, 1, 2, 3})
    assert 4 not in bus.done()


@pytest.mark.starts_no_swarm
def test_a_view_answer_must_make_the_view_it_names(small):
    # GIVEN agent 0 in a run of five, and answers "my view is ..." from agent 4
    bus = Bus(small, N)
    bus.run(CFG)
    bus.pump(limit=10)
    rt = bus.rts[0]
    view = rt.state.view

    def answer(members, digest_of, epoch, incarnation=1):
        env = Envelope(bus.keys.swarm, Kind.VIEW, "4", incarnation, 0, epoch, digest(digest_of), 0,
                       pack_map({"op": "view", "iteration": 0, "members": list(members)}))
        rt.on_payload("epos", bus.keys.epos("0", "view", "4"), env.encode())

    # THEN one whose members do not hash to its digest, or whose epoch is not theirs, is refused
    answer((0, 2, 3, 4), (0, 1, 3, 4), rt.epoch_of((0, 2, 3, 4)))
    answer((0, 2, 3, 4), (0, 2, 3, 4), rt.epoch_of((0, 2, 3, 4)) + 1)
    assert rt.meter.rejected["bad-view"] == 2
    # AND one of an earlier lifetime of agent 4 is a replay
    bus.alive(4, to=[0], incarnation=2)
    answer((0, 2, 3, 4), (0, 2, 3, 4), rt.epoch_of((0, 2, 3, 4)))
    assert rt.meter.rejected["stale-incarnation"] == 1
    assert rt.state.view == view


# --- real processes -----------------------------------------------------------------------------

AGENTS = 8


def _established_to(port: int) -> set[int]:
    """Local ports of this machine's ESTABLISHED TCP connections to `port` (the router's)."""
    out = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = open(table).read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            local, remote, state = f[1], f[2], f[3]
            if state == "01" and int(remote.rsplit(":", 1)[1], 16) == port:
                out.add(int(local.rsplit(":", 1)[1], 16))
    return out


async def _until(q: asyncio.Queue, pred, timeout: float, what: str) -> dict:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while (left := deadline - loop.time()) > 0:
        ev = await next_within(q, min(left, 0.25))
        if ev is not None and pred(ev):
            return ev
    raise AssertionError(f"no {what} within {timeout:g} s")


async def _links_gone(before: set[int], port: int, timeout: float) -> None:
    """Until none of the agents' connections of `before` is established any more (each agent's
    lease ran out and it closed its link; reconnection attempts open new ones)."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while _established_to(port) & before:
        assert loop.time() < deadline, f"links {sorted(_established_to(port) & before)} still up"
        await asyncio.sleep(0.05)  # polls the kernel's table: there is no event to wait on


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("heal8") / "ds", agents=AGENTS, plans=12, dim=64, seed=5)


def test_a_router_stalled_past_the_lease_mid_run_then_an_agent(dataset):
    cfg = EposConfig(iterations=150, seed=1, timeout=1.0)
    spec = SwarmSpec(str(dataset), list(range(AGENTS)), cfg, run_timeout_s=60)

    async def go():
        async with Swarm(spec) as sw:
            router = sw.children["router"]
            q = sw.observer.listen()
            # run 0: the router stopped (SIGSTOP) at iteration 5 until every agent's link to it
            # has lapsed, then SIGCONT: every agent saw all the others leave
            first = asyncio.create_task(sw.run())
            await _until(q, lambda e: e.get("ev") == "iteration" and e.get("run") == 0 and e["iteration"] >= 5,
                         60, "iteration 5 of run 0")
            links = _established_to(sw.port)
            assert len(links) >= AGENTS
            router.freeze()
            try:
                assert not first.done()
                await _links_gone(links, sw.port, 30)
            finally:
                router.unfreeze()
            r0 = await first
            healed = set()
            while not q.empty():
                ev = q.get_nowait()
                if ev.get("ev") == "healed" and ev.get("run") == 0:
                    healed.add(ev["agent"])
            # run 1: agent 3 stopped at iteration 5 until a survivor saw its lease run out
            second = asyncio.create_task(sw.run())
            await _until(q, lambda e: e.get("ev") == "iteration" and e.get("run") == 1 and e["iteration"] >= 5,
                         60, "iteration 5 of run 1")
            victim = sw.children["agent-3"]
            victim.freeze()
            try:
                await _until(q, lambda e: e.get("ev") == "detect" and e.get("run") == 1 and 3 in (e.get("gone") or []),
                             30, "the detection of agent 3")
            finally:
                victim.unfreeze()
            r1 = await second
            r2 = await sw.run()
            return healed, r0, r1, r2

    healed, r0, r1, r2 = asyncio.run(go())
    # THEN run 0 finishes, with everyone, in the view it started in: the stall was healed, not
    # waited out until the run timeout
    assert r0.completed and r0.stop_reason == "completed", r0.stop_reason
    assert healed  # the agents' reports that they were cut off went nowhere; these come after
    assert r0.survivors == list(range(AGENTS)) and set(r0.epochs) == {0}
    # AND run 1 finishes too (the survivors repaired around agent 3, which healed back into the
    # view it ran in and whose messages they refuse), and run 2 has everyone again
    assert r1.completed and set(r1.survivors) >= set(range(AGENTS)) - {3}, r1.stop_reason
    assert r2.completed and r2.survivors == list(range(AGENTS)), r2.stop_reason
    assert r2.messages == 2 * (AGENTS - 1) * cfg.iterations
