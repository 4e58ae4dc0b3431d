"""One agent process on its own: what it imports, and a clean exit on SIGTERM (its Zenoh session
closed, nothing left hanging)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from dorl_runtime.swarm.children import Children, dorl_command
from dorl_runtime.swarm.processes import free_port
from dorl_runtime.swarm.synthetic import write_synthetic_dataset

pytestmark = pytest.mark.timeout(60)


def test_agent_code_imports_neither_torch_nor_the_cli():
    code = (
        "import sys\n"
        "import dorl_runtime.cli.agent, dorl_runtime.agent.process, dorl_runtime.agent.runtime\n"
        "bad = sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'pydantic', 'yaml', 'scipy'})\n"
        "assert not bad, bad\n"
        "assert 'dorl_runtime.cli.main' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=30)


def test_a_flying_drone_imports_neither_torch_nor_scipy():
    """A drone holds a scenario (pydantic) and the world model, but not the learner (torch) nor
    scipy (43 MB of a drone's memory when the energy model used its root finder)."""
    code = (
        "import sys\n"
        "import dorl_runtime.agent.drone, dorl_runtime.agent.flight, dorl_runtime.agent.learning\n"
        "import dorl_runtime.agent.process, dorl_runtime.agent.command_line\n"
        "bad = sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'scipy', 'matplotlib', 'libsumo'})\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=30)


def test_agent_exits_cleanly_on_sigterm(tmp_path):
    ds = write_synthetic_dataset(tmp_path / "ds", agents=1, plans=2, dim=8)
    port = free_port()
    with Children(log_dir=str(tmp_path)) as kids:
        r = kids.spawn("router", dorl_command("router", "--listen", f"tcp/127.0.0.1:{port}"), stdout=subprocess.PIPE)
        assert r.proc.stdout.readline().startswith(b"dorl-router ready")
        a = kids.spawn("agent", [sys.executable, "-m", "dorl_runtime.agent", "--id", "0",
                                 "--connect", f"tcp/127.0.0.1:{port}", "--dataset", str(ds)])
        log = tmp_path / "agent.log"
        deadline = time.monotonic() + 30
        while b"agent up" not in (log.read_bytes() if log.exists() else b""):
            assert time.monotonic() < deadline and a.alive(), "the agent did not come up"
            time.sleep(0.05)  # another process's log: nothing to wait on but the file
        a.proc.send_signal(signal.SIGTERM)
        assert a.proc.wait(timeout=15) == 0
        assert b"agent stopped" in log.read_bytes()
