"""The fork server (swarm/forkserver.py) with real processes: a router, agents forked from the
pre-loaded server into their own process groups, logs and environments, a network namespace,
freeze/kill by group, exit statuses, death with the server, and the fall-back to fork + exec."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from cli_helpers import processes_mentioning

from dorl_runtime.swarm.children import Children, agent_command, dorl_command
from dorl_runtime.swarm.forkserver import ForkedProcess
from dorl_runtime.swarm.netns import Topology, netns_supported
from dorl_runtime.swarm.processes import free_port
from dorl_runtime.swarm.synthetic import write_synthetic_dataset

pytestmark = pytest.mark.timeout(120)


def _wait_for(what: str, check, timeout: float = 30.0):
    """Until `check()` is truthy (its value), or fail: other processes' logs and process states
    offer no event to wait on."""
    deadline = time.monotonic() + timeout
    while True:
        value = check()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.05)


def _log(path: Path) -> str:
    return path.read_text(errors="replace") if path.exists() else ""


def _state(pid: int) -> str:
    stat = Path(f"/proc/{pid}/stat").read_bytes()
    return stat[stat.rindex(b")") + 2:].split()[0].decode()


def _start_router(kids: Children, port: int, netns: str | None = None) -> None:
    # in a namespace of its own, with no credentials: only the test's veth reaches it
    listen = ["--listen", f"tcp/0.0.0.0:{port}", "--allow-open"] if netns else ["--listen", f"tcp/127.0.0.1:{port}"]
    r = kids.spawn("router", dorl_command("router", *listen), stdout=subprocess.PIPE, netns=netns)
    assert r.proc.stdout.readline().startswith(b"dorl-router ready")


def _forked_children(tmp_path: Path) -> Children:
    kids = Children(log_dir=str(tmp_path))
    assert kids.start_forkserver()
    assert kids.wait_forkserver(60), kids.forkserver_error
    return kids


def test_forked_agents_join_and_look_like_spawned_ones(tmp_path):
    # GIVEN a router, and a fork server whose imports are done with only its main thread running
    ds = write_synthetic_dataset(tmp_path / "ds", agents=2, plans=2, dim=8)
    port = free_port()
    with _forked_children(tmp_path) as kids:
        server = kids.forkserver.proc.pid
        assert len(os.listdir(f"/proc/{server}/task")) == 1  # Rust threads would show here too
        cmd = Path(f"/proc/{server}/cmdline").read_bytes().rstrip(b"\0").split(b"\0")
        assert cmd[1:3] == [b"-m", b"dorl_runtime.swarm.forkserver"] and len(cmd) == 5  # the padding is gone
        _start_router(kids, port)
        # WHEN two agents are forked in one batch
        a0, a1 = kids.spawn_many([
            (f"agent-{i}", agent_command("--id", str(i), "--connect", f"tcp/127.0.0.1:{port}", "--dataset", str(ds)),
             None, None) for i in (0, 1)], fork=True)
        # THEN both run as children of the server, each its own process group, and join the swarm
        assert isinstance(a0.proc, ForkedProcess) and kids.forked == 2
        for i, a in enumerate((a0, a1)):
            _wait_for(f"agent {i} up", lambda: "agent up" in _log(tmp_path / f"agent-{i}.log"))
            assert os.getpgid(a.pid) == a.pid and a.pid != server
            assert int(_state_field(a.pid, 4)) == server  # its parent
            assert Path(f"/proc/{a.pid}/comm").read_text().strip() == f"agent-{i}"
            # the command line a spawned agent would have: what `ps` and the tests look for
            cmd = Path(f"/proc/{a.pid}/cmdline").read_bytes().rstrip(b"\0").split(b"\0")
            assert [x.decode() for x in cmd] == a.proc.args and str(ds) in a.proc.args
        assert sorted(processes_mentioning(str(ds))) == sorted([a0.pid, a1.pid])
        assert "forked agent-0" in _log(tmp_path / "forkserver.log")
        # AND a forked agent stops on SIGTERM as a spawned one does: cleanly, exit 0
        a0.signal(signal.SIGTERM)
        assert a0.proc.wait(timeout=20) == 0 and a0.proc.poll() == 0 and not a0.alive()
        assert "agent stopped" in _log(tmp_path / "agent-0.log")
    # AND leaving Children stops the rest and then the server: nothing is left
    assert a1.proc.returncode is not None and kids.forkserver is None
    assert processes_mentioning(str(ds)) == []
    assert not os.path.exists(f"/proc/{server}") or _state(server) == "Z"


def _state_field(pid: int, n: int) -> str:
    """Field `n` (1-based, as in proc(5)) of /proc/PID/stat."""
    stat = Path(f"/proc/{pid}/stat").read_bytes()
    return stat[stat.rindex(b")") + 2:].split()[n - 3].decode()


def test_freeze_unfreeze_and_kill_by_process_group(tmp_path):
    ds = write_synthetic_dataset(tmp_path / "ds", agents=1, plans=2, dim=8)
    port = free_port()
    with _forked_children(tmp_path) as kids:
        _start_router(kids, port)
        a = kids.spawn("agent-0", agent_command("--id", "0", "--connect", f"tcp/127.0.0.1:{port}",
                                                "--dataset", str(ds)), fork=True)
        assert isinstance(a.proc, ForkedProcess)
        _wait_for("agent up", lambda: "agent up" in _log(tmp_path / "agent-0.log"))
        a.freeze()
        _wait_for("stopped", lambda: _state(a.pid) == "T", 10)
        assert a.alive() and a.frozen
        a.unfreeze()
        _wait_for("running again", lambda: _state(a.pid) != "T", 10)
        with pytest.raises(subprocess.TimeoutExpired):
            a.proc.wait(timeout=0.2)  # still running: the server has reported no exit
        a.kill()  # SIGKILL to the group, then the server's report of the exit
        assert a.proc.returncode == -signal.SIGKILL and not a.alive()
        assert not os.path.exists(f"/proc/{a.pid}")  # reaped by the server, no zombie left


def test_each_agent_sees_only_its_own_environment(tmp_path, monkeypatch):
    # GIVEN a fork server started with a password and an agent id in its own environment
    monkeypatch.setenv("DORL_ZENOH_PASSWORD", "servers-secret")
    monkeypatch.setenv("DORL_AGENT_ID", "99")
    ds = write_synthetic_dataset(tmp_path / "ds", agents=1, plans=2, dim=8)
    with _forked_children(tmp_path) as kids:
        base = {k: v for k, v in os.environ.items() if k not in ("DORL_ZENOH_PASSWORD", "DORL_AGENT_ID")}
        # WHEN agents are forked with environments of their own (`--id auto` reads DORL_AGENT_ID)
        argv = agent_command("--id", "auto", "--connect", "tcp/127.0.0.1:9", "--dataset", str(ds))
        seven, user_only, host = kids.spawn_many([
            ("agent-a", argv, {**base, "DORL_AGENT_ID": "7"}, None),
            ("agent-b", argv, {**base, "DORL_AGENT_ID": "8", "DORL_ZENOH_USER": "agent-8"}, None),
            ("agent-c", argv, {**base, "HOSTNAME": "drone-5"}, None),
        ], fork=True)
        assert all(isinstance(c.proc, ForkedProcess) for c in (seven, user_only, host))
        # THEN each exits as its own environment says, with the status and message on its log
        assert seven.proc.wait(timeout=30) == 2
        assert "agent_7.plans" in _log(tmp_path / "agent-a.log")
        # a user without a password: the server's password did not reach this agent
        assert user_only.proc.wait(timeout=30) == 2
        assert "authentication needs both a user and a password" in _log(tmp_path / "agent-b.log")
        # no DORL_AGENT_ID: the id comes from the host name, not the server's 99
        assert host.proc.wait(timeout=30) == 2
        assert "agent_5.plans" in _log(tmp_path / "agent-c.log")
        assert "99" not in _log(tmp_path / "agent-c.log")


def test_agents_die_with_the_fork_server(tmp_path):
    ds = write_synthetic_dataset(tmp_path / "ds", agents=2, plans=2, dim=8)
    port = free_port()
    with _forked_children(tmp_path) as kids:
        _start_router(kids, port)
        agents = kids.spawn_many([
            (f"agent-{i}", agent_command("--id", str(i), "--connect", f"tcp/127.0.0.1:{port}", "--dataset", str(ds)),
             None, None) for i in (0, 1)], fork=True)
        for i in (0, 1):
            _wait_for(f"agent {i} up", lambda: "agent up" in _log(tmp_path / f"agent-{i}.log"))
        # WHEN the server is SIGKILLed (as it is when the orchestrator dies: PR_SET_PDEATHSIG)
        kids.forkserver.proc.kill()
        # THEN its agents die too (their PR_SET_PDEATHSIG), and their handles say so
        for a in agents:
            assert a.proc.wait(timeout=20) == -signal.SIGKILL
        _wait_for("no agent left", lambda: processes_mentioning(str(ds)) == [], 20)
        # AND a later agent is spawned with fork + exec instead, and still runs
        later = kids.spawn("agent-0", agent_command("--id", "0", "--connect", f"tcp/127.0.0.1:{port}",
                                                    "--dataset", str(ds)), fork=True)
        assert isinstance(later.proc, subprocess.Popen)
        _wait_for("the spawned agent up", lambda: _log(tmp_path / "agent-0.log").count("agent up") == 2)
    assert processes_mentioning(str(ds)) == []


def test_fall_back_to_spawning(tmp_path, monkeypatch):
    ds = write_synthetic_dataset(tmp_path / "ds", agents=1, plans=2, dim=8)
    argv = agent_command("--id", "0", "--connect", "tcp/127.0.0.1:9", "--dataset", str(ds), "--plans", "x")
    # switched off
    monkeypatch.setenv("DORL_FORKSERVER", "0")
    with Children(log_dir=str(tmp_path)) as kids:
        assert not kids.start_forkserver() and kids.forkserver is None
        a = kids.spawn("agent-0", argv, fork=True)
        assert isinstance(a.proc, subprocess.Popen) and a.proc.wait(timeout=30) == 2
    monkeypatch.delenv("DORL_FORKSERVER")
    # a server that cannot load what agents need (a broken module first on its path) says so
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "structlog.py").write_text("raise ImportError('this machine has no structlog')\n")
    with Children(log_dir=str(tmp_path)) as kids:
        assert kids.start_forkserver(dict(os.environ, PYTHONPATH=str(broken)))
        assert not kids.wait_forkserver(60)
        assert "structlog" in kids.forkserver_error
        a = kids.spawn("agent-1", argv, fork=True)
        assert isinstance(a.proc, subprocess.Popen) and a.proc.wait(timeout=30) == 2
        # and what is not an agent is never forked
        b = kids.spawn("other", dorl_command("--help"), fork=True)
        assert isinstance(b.proc, subprocess.Popen) and b.proc.wait(timeout=30) == 0


@pytest.mark.skipif(not netns_supported(), reason="needs root and `ip netns` (network namespaces)")
def test_forked_into_its_network_namespace(tmp_path):
    ds = write_synthetic_dataset(tmp_path / "ds", agents=1, plans=2, dim=8)
    with Topology([0]) as topo, _forked_children(tmp_path) as kids:
        _start_router(kids, 7447, netns=topo.router_ns)
        link = topo.links[0]
        a = kids.spawn("agent-0", agent_command("--id", "0", "--connect", f"tcp/{link.router_addr}:7447",
                                                "--dataset", str(ds)), netns=link.netns, fork=True)
        assert isinstance(a.proc, ForkedProcess)
        # it reaches the router only across its veth, from inside the agent's namespace
        _wait_for("agent up", lambda: "agent up" in _log(tmp_path / "agent-0.log"))
        ns = os.stat(f"/run/netns/{link.netns}")
        mine = os.stat(f"/proc/{a.pid}/ns/net")
        assert (mine.st_dev, mine.st_ino) == (ns.st_dev, ns.st_ino)
        assert os.stat("/proc/self/ns/net").st_ino != mine.st_ino
        kids.stop_all()  # before the namespaces go
        assert a.proc.returncode is not None


@pytest.mark.starts_no_swarm
def test_what_the_fork_server_runs():
    from dorl_runtime.swarm.forkserver import forkable

    assert forkable(agent_command("--id", "0"))
    assert forkable(dorl_command("world", "--swarm", "x"))
    assert not forkable(dorl_command("learner", "--swarm", "x")), "the learner imports torch: spawned"
    assert not forkable(dorl_command("router")) and not forkable(dorl_command())
    assert not forkable(["python3", "-c", "pass"])


def test_a_flying_swarms_world_is_forked_and_flies_as_a_spawned_one(tmp_path):
    import json
    import sys

    def fly(logs: Path, fork: str) -> dict:
        logs.mkdir()
        proc = subprocess.run([sys.executable, "-m", "dorl_runtime", "swarm", "fly", "--agents", "2", "--method",
                               "greedy", "--periods", "1", "--seeds", "1", "--log-dir", str(logs), "--json"],
                              capture_output=True, text=True, timeout=120, env={**os.environ, "DORL_FORKSERVER": fork})
        assert proc.returncode == 0, proc.stderr
        return json.loads(proc.stdout)

    # GIVEN a swarm flown with the fork server, and the same with every process spawned
    forked, spawned = fly(tmp_path / "forked", "1"), fly(tmp_path / "spawned", "0")
    # THEN the first one's world came from the server, and both flew the same episode
    assert "forked world pid" in _log(tmp_path / "forked" / "forkserver.log")
    assert "world up" in _log(tmp_path / "forked" / "world.log") and "world up" in _log(tmp_path / "spawned" / "world.log")
    assert forked["metrics"] == spawned["metrics"]
