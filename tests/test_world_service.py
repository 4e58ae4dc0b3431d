"""The world service: its message handling driven in memory (every path, a fake clock for the
period timeout), then `dorl world` as a real process behind a real Zenoh router, spoken to by a
Zenoh session in this test the way drones and the orchestrator speak to it."""

from __future__ import annotations

import queue
import signal
import subprocess
import threading
import time

import msgpack
import numpy as np
import pytest

from dorl_runtime.agent.commands import CTL_SENDER
from dorl_runtime.agent.envelope import Envelope, EnvelopeRejected, Kind, open_envelope
from dorl_runtime.agent.keys import Keys
from dorl_runtime.agent.world_protocol import WORLD_SENDER, EpisodeStart, Flight, Readings, WorldCommand
from dorl_runtime.agent.zconf import ZenohOptions, open_session
from dorl_runtime.config import ScenarioConfig
from dorl_runtime.env.baselines import greedy_execution
from dorl_runtime.env.episodes import EpisodeResult
from dorl_runtime.env.traffic.testbed import load_testbed
from dorl_runtime.env.world import Execution, World
from dorl_runtime.swarm.children import Children, dorl_command
from dorl_runtime.swarm.processes import free_port
from dorl_runtime.world.core import WorldCore, WorldState, WorldStateError
from dorl_runtime.env.world import WorldError
from dorl_runtime.world.service import WorldService, check_start_fits, resume_core

from cli_helpers import dorl

# a real router and service on a 1 s lease: on the swarm lane (tests/conftest.py), off the cores of
# the other swarm tests; the tests in memory and the refusals before joining are not
pytestmark = pytest.mark.timeout(90)

SWARM = "wtest"
KEYS = Keys(SWARM)
CFG = ScenarioConfig(drones=2, periods=2)
V = load_testbed("dense").values


def ctl(cmd: WorldCommand, sender: str = CTL_SENDER, kind: Kind = Kind.CTL) -> bytes:
    return Envelope(SWARM, kind, sender, 1, -1, 0, "", -1, cmd.to_body()).encode()


def flight_query(drone: int, flight: Flight) -> bytes:
    return Envelope(SWARM, Kind.WORLD, str(drone), 1, flight.episode, 0, "", flight.t, flight.to_body()).encode()


def opened(payload: bytes, kind: Kind) -> Envelope:
    env = open_envelope(payload, SWARM)
    assert env.kind is kind and env.sender == WORLD_SENDER
    return env


def readings_of(reply: bytes) -> Readings:
    return Readings.from_body(opened(reply, Kind.WORLD).body)


def report_of(payload: bytes) -> dict:
    return msgpack.unpackb(opened(payload, Kind.REPORT).body)


class Pilot:
    """Flies the swarm's drones greedily through an in-process reference world, so the flights are
    real plans and the expected truth is known."""

    def __init__(self, seed: int) -> None:
        self.ref = World(CFG, V)
        self.ref.reset(seed=seed)
        self.outcomes = []
        self._plans = None

    def flights(self, episode: int) -> list[Flight]:
        ref, p = self.ref, greedy_execution(self.ref)
        self._plans = p
        return [Flight(episode, ref.t, int(ref.stations[u]), int(p.dest[u]), float(p.cost[u]), p.ones[u], p.visits[u])
                for u in range(CFG.drones)]

    def expected_values(self, flight: Flight) -> np.ndarray:
        return V[self.ref.period].ravel()[flight.ones].astype(np.float64)

    def land(self) -> None:
        self.outcomes.append(self.ref.execute(self._plans))

    def mean_metrics(self, seed: int) -> dict:
        return EpisodeResult("greedy", seed, tuple(self.outcomes)).mean_metrics()


# --- in memory --------------------------------------------------------------------------------------


class MemoryDriver:
    """Puts collected in order, timers held until a test fires them (the fake clock)."""

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []
        self.timers: dict[object, float] = {}

    def put(self, key: str, payload: bytes) -> None:
        self.puts.append((key, payload))

    def set_timer(self, token, delay: float) -> None:
        self.timers[token] = delay

    def cancel_timer(self, token) -> None:
        self.timers.pop(token, None)

    def on(self, key: str) -> list[bytes]:
        return [p for k, p in self.puts if k == key]

    def reports(self, ev: str) -> list[dict]:
        return [r for r in map(report_of, self.on(KEYS.world_report)) if r["ev"] == ev]


def service() -> tuple[WorldService, MemoryDriver]:
    d = MemoryDriver()
    s = WorldService(WorldCore(CFG, V), KEYS, 7, put=d.put, set_timer=d.set_timer, cancel_timer=d.cancel_timer,
                     period_timeout_s=2.5)
    return s, d


@pytest.mark.starts_no_swarm
def test_an_episode_in_memory_reports_every_period_and_the_ground_truth():
    s, d = service()
    s.on_ctl(ctl(WorldCommand("episode", 1, 5)))
    [start] = [EpisodeStart.from_body(opened(p, Kind.WORLD).body) for p in d.on(KEYS.world_episode)]
    pilot = Pilot(5)
    assert start.start == pilot.ref.start and d.reports("episode-started")[0]["drones"] == CFG.drones
    for t in range(CFG.periods):
        for u, f in enumerate(pilot.flights(1)):
            got = readings_of(s.on_sense(flight_query(u, f)))
            assert (got.episode, got.t) == (1, t) and np.array_equal(got.values, pilot.expected_values(f))
        pilot.land()
    assert [(r["t"], r["reason"], r["missing"]) for r in d.reports("period")] == [(0, "all-flew", []), (1, "all-flew", [])]
    [ep] = d.reports("episode")
    assert ep["metrics"] == pilot.mean_metrics(5) and ep["rejected"] == {} and ep["refused"] == {}
    meter = ep["meter"]
    assert meter["received"]["sense"][0] == 4 and meter["sent"]["sense"][0] == 4
    assert meter["received"]["ctl"][0] == 1 and meter["sent"]["episode"][0] == 1
    assert meter["sent"]["report"][0] == 1 + CFG.periods  # the episode's own report is sent after
    assert d.timers == {}  # every period closed before its timeout


@pytest.mark.starts_no_swarm
def test_the_period_timeout_closes_a_period_without_the_silent_drone():
    s, d = service()
    s.on_ctl(ctl(WorldCommand("episode", 1, 5)))
    pilot = Pilot(5)
    f0 = pilot.flights(1)[0]
    assert d.timers == {}  # no flight yet, no timeout running
    readings_of(s.on_sense(flight_query(0, f0)))
    [(token, delay)] = d.timers.items()
    assert delay == 2.5
    del d.timers[token]
    s.on_timer(token)  # the fake clock: 2.5 s later
    [period] = d.reports("period")
    assert (period["t"], period["reason"], period["missing"]) == (0, "timeout", [1])
    s.on_timer(token)  # a late duplicate firing closes nothing more
    assert len(d.reports("period")) == 1


@pytest.mark.starts_no_swarm
def test_bad_commands_and_garbage_queries_are_counted_and_answered():
    s, d = service()
    s.on_ctl(ctl(WorldCommand("episode", 1, 5), sender="7"))  # a drone may not start episodes
    s.on_ctl(ctl(WorldCommand("episode", 1, 5), kind=Kind.REPORT))
    s.on_ctl(b"\x00garbage")
    assert d.puts == [] and s.rejected == {"bad-sender": 2, "not-msgpack": 1}
    for payload, reason in ((b"garbage", "not-msgpack"),
                            (Envelope(SWARM, Kind.WORLD, "x1", 1, 1, 0, "", 0, b"").encode(), "bad-sender"),
                            (Envelope(SWARM, Kind.WORLD, "0", 1, 1, 0, "", 0, b"\x93").encode(), "bad-body")):
        with pytest.raises(EnvelopeRejected) as err:
            readings_of(s.on_sense(payload))
        assert err.value.reason == "world-refused" and err.value.detail.startswith(reason)
    s.on_ctl(ctl(WorldCommand("episode", 3, 5)))
    s.on_ctl(ctl(WorldCommand("episode", 2, 5)))  # older than the last: refused
    s.on_ctl(ctl(WorldCommand("episode", 3, 5)))  # the same again: the start is sent again
    starts = [EpisodeStart.from_body(opened(p, Kind.WORLD).body) for p in d.on(KEYS.world_episode)]
    assert [st.episode for st in starts] == [3, 3] and s.rejected["stale-episode"] == 1
    s.on_ctl(ctl(WorldCommand("stop")))
    assert s.stop_requested


@pytest.mark.starts_no_swarm
def test_a_map_whose_episode_start_no_drone_could_open_is_refused_at_start():
    big = ScenarioConfig(grid={"rows": 40, "cols": 40}, drones=2, periods=2)
    values = np.random.default_rng(0).poisson(3.0, size=(20, 1600, 30))
    with pytest.raises(WorldError, match=r"1600 cells × 30 slots × 3 past periods\) takes 1204224 bytes"):
        check_start_fits(WorldCore(big, values))
    check_start_fits(WorldCore(CFG, V))  # the shipped testbeds fit easily


def alive_key(drone: int, incarnation: int = 1) -> str:
    return KEYS.alive(str(drone), incarnation)


@pytest.mark.starts_no_swarm
def test_a_drone_whose_token_goes_is_not_waited_for_and_a_new_token_waits_for_the_next_episode():
    s, d = service()
    for u in range(CFG.drones):
        s.on_liveliness(alive_key(u), deleted=False)
    s.on_ctl(ctl(WorldCommand("episode", 1, 5)))
    pilot = Pilot(5)
    f0, _f1 = pilot.flights(1)
    readings_of(s.on_sense(flight_query(0, f0)))
    # WHEN drone 1's process dies (its token goes), THEN the period closes without it at once
    s.on_liveliness(alive_key(1), deleted=True)
    s.on_liveliness(alive_key(1), deleted=True)  # Zenoh may say it twice
    [period] = d.reports("period")
    assert (period["t"], period["reason"], period["missing"]) == (0, "survivors-flew", [1])
    assert d.timers == {}  # nothing left to time out
    # AND a restarted drone 1 (a new incarnation) is not waited for in this episode
    s.on_liveliness(alive_key(1, incarnation=2), deleted=False)
    pilot.ref.execute(without_drone(pilot, 1))
    readings_of(s.on_sense(flight_query(0, pilot.flights(1)[0])))
    [_, period] = d.reports("period")
    assert (period["t"], period["reason"], period["missing"]) == (1, "survivors-flew", [1])
    # the next episode waits for it again; one gone before the start is not waited for at all
    s.on_liveliness(alive_key(0), deleted=True)
    s.on_ctl(ctl(WorldCommand("episode", 2, 5)))
    assert d.reports("episode-started")[-1]["absent"] == [0]
    assert s.core.state.departed == {0}
    s.on_liveliness("dorl/other/alive/1/1", deleted=True)
    s.on_liveliness(KEYS.alive("x", 1), deleted=True)
    assert s.rejected == {"bad-liveliness-key": 2}


def without_drone(pilot: Pilot, gone: int):
    """The pilot's last plans with one drone not taking off (the world's view of that period)."""
    p, st = pilot._plans, pilot.ref.stations
    keep = [u != gone for u in range(CFG.drones)]
    return Execution(
        ones=tuple(o if k else np.zeros(0, np.int32) for o, k in zip(p.ones, keep)),
        cost=np.where(keep, p.cost, 0.0), dest=np.where(keep, p.dest, st),
        visits=tuple(v if k else np.zeros(0, np.int64) for v, k in zip(p.visits, keep)),
    )


@pytest.mark.starts_no_swarm
def test_a_world_restarted_on_its_state_file_resumes_the_episode(tmp_path):
    # GIVEN a world with a state file that dies after period 0 and drone 0's flight of period 1
    path = tmp_path / "state.json"
    s, d = service_with_state(path)
    s.on_ctl(ctl(WorldCommand("episode", 1, 5)))
    pilot = Pilot(5)
    for u, f in enumerate(pilot.flights(1)):
        readings_of(s.on_sense(flight_query(u, f)))
    pilot.land()
    f0, f1 = pilot.flights(1)
    first = readings_of(s.on_sense(flight_query(0, f0)))
    # WHEN a new world starts on the same file
    again, d2 = service_with_state(path)
    assert resume_core(again.core, again.state)
    again.resumed()
    # THEN it says where it resumed, and starts the period's timeout (its drones may be gone on)
    [resumed] = d2.reports("resumed")
    assert (resumed["episode"], resumed["t"], resumed["flown"]) == (1, 1, [0])
    assert list(d2.timers.values()) == [2.5]
    # AND drone 0 asking again gets the same readings; drone 1's flight ends the episode as uninterrupted
    assert np.array_equal(readings_of(again.on_sense(flight_query(0, f0))).values, first.values)
    readings_of(again.on_sense(flight_query(1, f1)))
    pilot.land()
    [ep] = d2.reports("episode")
    assert ep["metrics"] == pilot.mean_metrics(5) and ep["missing"] == {}
    assert ep["closed_by"] == ["all-flew", "all-flew"] and ep["repeated"] == 1
    # a world with no file yet starts fresh; one on a file of another scenario is refused
    assert resume_core(WorldCore(CFG, V), WorldState(tmp_path / "none.json")) is False
    other = WorldCore(ScenarioConfig(drones=3, periods=2), V)
    with pytest.raises(WorldStateError, match="state.json: the state is of another scenario"):
        resume_core(other, WorldState(path))


def service_with_state(path) -> tuple[WorldService, MemoryDriver]:
    d = MemoryDriver()
    s = WorldService(WorldCore(CFG, V), KEYS, 7, put=d.put, set_timer=d.set_timer, cancel_timer=d.cancel_timer,
                     period_timeout_s=2.5, state=WorldState(path))
    return s, d


# --- a real process ---------------------------------------------------------------------------------


class Client:
    """A Zenoh session in the test: watches the world's liveliness, starts and reads reports."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_session(ZenohOptions(mode="client", connect=(endpoint,)))
        self.alive = threading.Event()
        self.starts: queue.Queue = queue.Queue()
        self.reports: queue.Queue = queue.Queue()
        s = self.session
        self._subs = [
            s.liveliness().declare_subscriber(KEYS.world_alive_all, lambda _s: self.alive.set(), history=True),
            s.declare_subscriber(KEYS.world_episode, lambda x: self.starts.put(bytes(x.payload.to_bytes()))),
            s.declare_subscriber(KEYS.world_report, lambda x: self.reports.put(bytes(x.payload.to_bytes()))),
        ]

    def command(self, cmd: WorldCommand) -> None:
        self.session.put(KEYS.world_ctl, ctl(cmd))

    def sense(self, payload: bytes, as_drone: str | None = None) -> bytes:
        """The world's answer to a flight, asked on the key of its sender (or of `as_drone`)."""
        try:
            drone = as_drone or open_envelope(payload, KEYS.swarm).sender
        except EnvelopeRejected:  # garbage: asked on some drone's key
            drone = "0"
        began = time.monotonic()
        replies = list(self.session.get(KEYS.world_sense(drone), payload=payload, timeout=10))
        assert len(replies) == 1 and replies[0].ok is not None, replies
        # the get ends when the world finalizes the query, not at its 10 s timeout
        assert time.monotonic() - began < 8, "the world replied but left the query open"
        return bytes(replies[0].ok.payload.to_bytes())

    def report(self, ev: str, timeout: float = 15) -> dict:
        while True:
            r = report_of(self.reports.get(timeout=timeout))
            if r["ev"] == ev:
                return r

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.session.close()


@pytest.fixture
def world(tmp_path):
    """A router and `dorl world` on it (2 drones, 2 periods, 3 s period timeout), and a client."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with Children(log_dir=str(tmp_path)) as kids:
        r = kids.spawn("router", dorl_command("router", "--listen", endpoint), stdout=subprocess.PIPE)
        assert r.proc.stdout.readline().startswith(b"dorl-router ready")
        w = kids.spawn("world", dorl_command(
            "world", "--swarm", SWARM, "--connect", endpoint, "--testbed", "dense",
            "--set", f"drones={CFG.drones}", "--set", f"periods={CFG.periods}", "--period-timeout", "3",
        ))
        client = Client(endpoint)
        try:
            log = tmp_path / "world.log"
            assert client.alive.wait(30), f"the world did not come up:\n{log.read_text() if log.exists() else ''}"
            yield client, w, log
        finally:
            client.close()


def test_dorl_world_serves_an_episode_refusals_garbage_and_a_timeout(world):
    client, proc, log = world
    # GIVEN a world that is alive, WHEN the orchestrator starts episode 1
    client.command(WorldCommand("episode", 1, 9))
    start = EpisodeStart.from_body(opened(client.starts.get(timeout=15), Kind.WORLD).body)
    started = client.report("episode-started")
    pilot = Pilot(9)
    assert (start.episode, start.start, start.drones) == (1, pilot.ref.start, (0, 1)) and started["start"] == start.start
    # a drone that claims to leave from a station it is not at is refused; garbage is refused too
    f = pilot.flights(1)[1]
    teleport = Flight(1, 0, (f.origin + 1) % CFG.stations, f.dest, f.cost, f.ones, f.visits)
    with pytest.raises(EnvelopeRejected, match="teleport"):
        readings_of(client.sense(flight_query(1, teleport)))
    with pytest.raises(EnvelopeRejected, match="not-msgpack"):
        readings_of(client.sense(b"\xc1 not an envelope"))
    # THEN 2 drones × 2 periods read exactly the testbed's values of their own cell-minutes
    for t in range(CFG.periods):
        for u, f in enumerate(pilot.flights(1)):
            got = readings_of(client.sense(flight_query(u, f)))
            assert got.t == t and np.array_equal(got.values, pilot.expected_values(f))
        pilot.land()
        period = client.report("period")
        assert (period["t"], period["reason"], period["missing"]) == (t, "all-flew", [])
    episode = client.report("episode")
    assert episode["metrics"] == pilot.mean_metrics(9)
    assert episode["refused"] == {"teleport": 1} and episode["rejected"] == {"not-msgpack": 1}
    assert episode["meter"]["received"]["sense"][0] == 2 + CFG.drones * CFG.periods
    # WHEN in episode 2 only drone 0 flies, THEN the period times out without drone 1
    client.command(WorldCommand("episode", 2, 9))
    client.report("episode-started")
    f0 = Pilot(9).flights(2)[0]
    readings_of(client.sense(flight_query(0, f0)))
    period = client.report("period", timeout=20)
    assert (period["episode"], period["t"], period["reason"], period["missing"]) == (2, 0, "timeout", [1])
    # and a stop command ends the service cleanly
    client.command(WorldCommand("stop"))
    assert proc.proc.wait(timeout=15) == 0, log.read_text()
    assert "world stopped" in log.read_text()


def test_dorl_world_exits_cleanly_on_sigterm(world):
    _client, proc, log = world
    proc.proc.send_signal(signal.SIGTERM)
    assert proc.proc.wait(timeout=15) == 0, log.read_text()
    assert "world stopped" in log.read_text()


# --- the command line -------------------------------------------------------------------------------


@pytest.mark.starts_no_swarm
@pytest.mark.parametrize(("args", "says"), [
    (["--set", "drones=0"], "drones"),
    (["--period-timeout", "0"], "period_timeout_s=0.0"),
    (["--testbed", "/nonexistent/tb.npz"], "tb.npz"),
    (["--swarm", "a/b"], "swarm name"),
    (["--incarnation", "-1"], "--incarnation"),
    (["--set", "periods=10000"], "fewer than periods=10000"),
    (["--state", "/nonexistent/folder/state.json"], "no folder /nonexistent/folder"),
])
def test_bad_options_are_one_line_and_exit_2(args, says):
    proc = dorl("world", "--connect", f"tcp/127.0.0.1:{free_port()}", *args, check=False, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("dorl: error:") and says in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


def test_dorl_world_killed_and_started_again_on_its_state_file_resumes_the_episode(tmp_path):
    # GIVEN `dorl world --state FILE` behind a router, flying episode 1 of 2 drones
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    state = tmp_path / "world-state.json"

    def world_argv(incarnation: int) -> list[str]:
        return dorl_command("world", "--swarm", SWARM, "--connect", endpoint, "--testbed", "dense",
                            "--set", f"drones={CFG.drones}", "--set", f"periods={CFG.periods}",
                            "--state", str(state), "--incarnation", str(incarnation))

    with Children(log_dir=str(tmp_path)) as kids:
        r = kids.spawn("router", dorl_command("router", "--listen", endpoint), stdout=subprocess.PIPE)
        assert r.proc.stdout.readline().startswith(b"dorl-router ready")
        kids.spawn("world", world_argv(1))
        client = Client(endpoint)
        try:
            assert client.alive.wait(30), (tmp_path / "world.log").read_text()
            client.command(WorldCommand("episode", 1, 9))
            client.report("episode-started")
            pilot = Pilot(9)
            for u, f in enumerate(pilot.flights(1)):
                readings_of(client.sense(flight_query(u, f)))
            pilot.land()
            f0, f1 = pilot.flights(1)
            first = readings_of(client.sense(flight_query(0, f0)))
            # WHEN the world is killed mid-period and started again on the same file
            kids["world"].kill()
            kids.spawn("world", world_argv(2))
            resumed = client.report("resumed", timeout=30)
            assert (resumed["episode"], resumed["t"], resumed["flown"]) == (1, 1, [0])
            wait_for_token(client, KEYS.world_alive(2))
            # THEN the period goes on: drone 0 asking again reads the same, drone 1 flies, and the
            # episode's truth is the uninterrupted one
            assert np.array_equal(readings_of(client.sense(flight_query(0, f0))).values, first.values)
            readings_of(client.sense(flight_query(1, f1)))
            pilot.land()
            episode = client.report("episode")
            assert episode["metrics"] == pilot.mean_metrics(9) and episode["missing"] == {}
        finally:
            client.close()


def wait_for_token(client: Client, key: str, timeout: float = 30) -> None:
    """Until a liveliness token is seen (each get waits for the router's answer, up to 1 s)."""
    deadline = time.monotonic() + timeout
    while not any(r.ok is not None for r in client.session.liveliness().get(key, timeout=1.0)):
        assert time.monotonic() < deadline, f"no {key} within {timeout} s"


@pytest.mark.starts_no_swarm
def test_a_state_file_that_cannot_be_resumed_is_refused_before_joining(tmp_path):
    state = tmp_path / "state.json"
    state.write_text("{half a file")
    proc = dorl("world", "--connect", f"tcp/127.0.0.1:{free_port()}", "--state", str(state), check=False, timeout=60)
    assert proc.returncode == 2 and "state.json: not a world state (not JSON" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr
