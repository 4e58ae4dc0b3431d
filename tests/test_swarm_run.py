"""A real swarm: a `dorl router` process and agent processes over Zenoh on loopback.

One swarm serves several checks (bring-up costs seconds): the same selections as `dorl epos
run`, only aggregates on the wire, and thousands of hostile payloads that change nothing.
"""

from __future__ import annotations

import asyncio
import json
import random
import subprocess
import threading

import msgpack
import numpy as np
import pytest
from cli_helpers import running_swarm

from dorl_runtime.agent.envelope import Envelope, Kind, open_envelope, pack_map
from dorl_runtime.agent.zconf import ZenohOptions, open_session
from dorl_runtime.epos import wire
from dorl_runtime.epos.dataset import read_dataset
from dorl_runtime.epos.engine import run_cores
from dorl_runtime.epos.messages import Down, Up
from dorl_runtime.epos.problem import EposConfig
from dorl_runtime.epos.tree import build_tree
from dorl_runtime.swarm.children import dorl_command
from dorl_runtime.swarm.synthetic import write_synthetic_dataset

pytestmark = pytest.mark.timeout(120)
AGENTS = 7
CFG = EposConfig(iterations=25, seed=11, timeout=1.0)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("swarm") / "ds", agents=AGENTS, plans=10, dim=96, ones=7, seed=3)


@pytest.fixture(scope="module")
def swarm(dataset):
    yield from running_swarm(dataset, AGENTS, CFG)


def _reference(dataset, cfg: EposConfig = CFG, extra: tuple[str, ...] = ()) -> dict:
    """`dorl epos run --json` when the EPOS command is there, else the engine it runs."""
    from dorl_runtime.cli.main import build_parser

    choices = build_parser()._subparsers._group_actions[0].choices
    if "epos" in choices:
        res = subprocess.run(
            dorl_command("epos", "run", "--dataset", str(dataset), "--json", "--iterations",
                         str(cfg.iterations), "--seed", str(cfg.seed), *extra),
            capture_output=True, text=True, timeout=120, check=True,
        )
        return json.loads(res.stdout)
    return run_cores(read_dataset(dataset).problem(), cfg).to_json()


def test_swarm_selects_what_epos_run_selects(swarm, dataset):
    sw, loop = swarm
    report = loop.run_until_complete(sw.run())
    ref = _reference(dataset)
    assert report.completed
    assert report.selected == [list(s) for s in ref["selected"]]
    assert report.global_cost == ref["global_cost"]
    # exactly 2·(U − 1) messages per iteration, and every agent's sent bytes add up
    assert set(n for n, _ in report.messages_by_iteration.values()) == {2 * (AGENTS - 1)}
    assert report.messages == 2 * (AGENTS - 1) * CFG.iterations
    assert report.wire_bytes["total"] > report.bytes > 0


def test_per_agent_weights_and_local_cost_match_epos_run(swarm, dataset):
    # one β per agent and another local cost: every agent must pick its own weight
    from dataclasses import replace

    sw, loop = swarm
    betas = tuple(round(0.1 + 0.1 * i, 2) for i in range(AGENTS))
    cfg = replace(CFG, beta=betas, alpha=0.1, local_cost="pref")
    sw.spec.epos = cfg
    try:
        report = loop.run_until_complete(sw.run())
    finally:
        sw.spec.epos = CFG
    ref = _reference(dataset, cfg, ("--beta", ",".join(map(str, betas)), "--alpha", "0.1", "--local-cost", "pref"))
    assert report.completed
    assert report.selected == [list(s) for s in ref["selected"]]
    assert report.global_cost == ref["global_cost"]
    assert report.unfairness == ref["unfairness"] and report.local_cost == ref["local_cost"]


def _walk(obj):
    if isinstance(obj, dict):
        for v in obj.values():
            yield from _walk(v)
    elif isinstance(obj, list):
        yield obj
        for v in obj:
            yield from _walk(v)


def test_only_aggregates_travel(swarm, dataset):
    # GIVEN an observer with the swarm's credentials listening to everything under dorl/
    sw, loop = swarm
    data = read_dataset(dataset)
    plans = [v for vals in data.values for v in vals]
    seen: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def on_sample(sample):
        with lock:
            seen.append((str(sample.key_expr), bytes(sample.payload.to_bytes())))

    opts = ZenohOptions(mode="client", connect=(f"unixsock-stream/{sw.socket_path}",), credentials=sw.creds)
    with open_session(opts) as s:
        sub = s.declare_subscriber(f"{sw.keys.prefix}/**", on_sample)
        try:
            report = loop.run_until_complete(sw.run())
        finally:
            sub.undeclare()
    assert report.completed
    # THEN every payload is a known envelope, EPOS messages carry only subtree sums and the
    # global response, and no report carries any vector at all.
    kinds = set()
    globals_by_iteration = {}
    tree = build_tree(range(AGENTS), CFG.children)
    for key, payload in seen:
        env = open_envelope(payload, sw.spec.swarm)
        kinds.add(env.kind)
        if env.kind is Kind.EPOS:
            msg = wire.decode(env.body)
            if isinstance(msg, Up) and not tree[msg.sender].is_leaf:
                # A leaf's subtree sum is its own plan: EPOS's own limit, shared with the
                # reference. An inner node's sum must never be one agent's plan.
                assert not any(np.array_equal(msg.response, p) for p in plans), key
            if isinstance(msg, Down):
                g = globals_by_iteration.setdefault(msg.iteration, msg.response)
                assert np.array_equal(g, msg.response), "a Down message carried something other than G"
        elif env.kind in (Kind.REPORT, Kind.CTL):
            body = msgpack.unpackb(env.body, strict_map_key=False)
            for lst in _walk(body):
                assert len(lst) < data.dim, f"a {env.kind.name} on {key} carries a vector"
            assert not {"battery", "position", "station", "plan_vector"} & set(body)
    assert Kind.EPOS in kinds and Kind.REPORT in kinds
    assert len(globals_by_iteration) == CFG.iterations


def _hostile_payloads(sw, rng: random.Random, n: int):
    swarm = sw.spec.swarm
    run = sw.run_counter  # the run about to start
    good_up = wire.encode(Up(run, 0, 0, 3, 1, np.ones(96), 0.5, 0.25))

    def env(**kw):
        base = dict(swarm=swarm, kind=Kind.EPOS, sender="3", incarnation=1, run=run, epoch=0,
                    view="nope", iteration=0, body=good_up)
        base.update(kw)
        return Envelope(**base).encode()

    makers = [
        lambda: bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 200))),  # garbage
        lambda: msgpack.packb(["dorl", 99, swarm, 1, "3", 1, run, 0, "x", 0, b""]),  # wrong schema
        lambda: env(swarm="someone-else"),  # wrong swarm
        lambda: env(run=run - 1 if run else 10**9 + 7, view="x"),  # stale (or far-future) run
        lambda: env(epoch=0, view="bad-digest"),  # same run, another view
        lambda: env(body=b"\x93\x01\x02"),  # not an EPOS body
        lambda: env(sender="zz"),  # not an agent
        lambda: env(kind=Kind.VIEW, body=pack_map({"op": "sync", "iteration": 0}), view="x"),
        lambda: env(kind=Kind.SHARE, body=b"\x00"),
        lambda: Envelope(swarm, Kind.CTL, "ctl", 0, run, 0, "", -1, pack_map({"cmd": "reboot"})).encode(),
        lambda: Envelope(swarm, Kind.CTL, "ctl", 0, run, 0, "", -1, b"\xff\xff").encode(),
    ]
    keys = []
    for a in range(AGENTS):
        # what agent 3's user may write (the router refuses the rest): a peer holding its password
        keys += [sw.keys.epos(str(a), p, "3") for p in ("up", "down", "view", "junk")]
    keys.append(sw.keys.share("3"))
    keys.append(sw.keys.ctl)
    for _ in range(n):
        yield rng.choice(keys), rng.choice(makers)()
    for key in (sw.keys.epos("0", "up", "3"), sw.keys.ctl):
        yield key, b"\x00" * (2 << 20)  # oversized


def test_hostile_payloads_change_nothing(swarm, dataset):
    sw, loop = swarm
    # GIVEN a flood of hostile payloads on every key the agents listen to, during runs
    rng = random.Random(7)
    payloads = list(_hostile_payloads(sw, rng, 4000))
    opts = ZenohOptions(mode="client", connect=(f"unixsock-stream/{sw.socket_path}",),
                        credentials=sw.processes.credentials_for("agent-3"))
    want = {"not-msgpack", "wrong-swarm"}
    with open_session(opts) as s:
        # malformed liveliness tokens under the swarm's prefix: not agents, never members
        bad_tokens = [s.liveliness().declare_token(f"{sw.keys.prefix}/alive/{k}") for k in ("zz/1", "4/x", "-/-")]
        go, stop = threading.Event(), threading.Event()

        def flood():
            # pass after pass until told to stop: a run counts what its agents refused while it ran,
            # and a quick run may end before a single pass reaches them
            go.wait(10)
            while not stop.is_set():
                for key, payload in payloads:
                    if stop.is_set():
                        return
                    s.put(key, payload)

        t = threading.Thread(target=flood, daemon=True)
        t.start()

        async def run_while_flooding():
            task = asyncio.ensure_future(sw.run())
            go.set()
            return await task

        try:
            runs = [loop.run_until_complete(run_while_flooding())]
            # more runs under the flood until the agents refused both kinds (bounded)
            while not want <= {r for run in runs for r in run.rejected} and len(runs) < 40:
                runs.append(loop.run_until_complete(sw.run()))
        finally:
            stop.set()
            t.join(30)
        # and a run once the flood is over: agents that survived it run as before
        after = loop.run_until_complete(sw.run())
        for tok in bad_tokens:
            tok.undeclare()
    # THEN every run finished with the right selections, and agents counted what they refused
    ref = _reference(dataset)
    for r in (*runs, after):
        assert r.completed
        assert r.selected == [list(x) for x in ref["selected"]]
    rejected = {reason for run in runs for reason in run.rejected}
    assert want <= rejected, [run.rejected for run in runs]
    assert all(r.survivors == list(range(AGENTS)) for r in (*runs, after))


def test_a_run_every_agent_refuses_as_stale_ends_at_once_and_says_why(swarm, dataset):
    sw, loop = swarm
    loop.run_until_complete(sw.run())  # every agent is past run 0 now
    # WHEN run 0 is commanded again
    report = loop.run_until_complete(sw.run(0))
    # THEN every agent said it refused it (not a time-out), and the report counts and names it
    assert not report.completed
    assert report.stop_reason.startswith("refused by every member: stale-run"), report.stop_reason
    assert report.rejected.get("stale-run", 0) >= AGENTS, report.rejected
    # AND the swarm runs the next free run as before
    assert loop.run_until_complete(sw.run(loop.run_until_complete(sw.next_free_run()))).completed
