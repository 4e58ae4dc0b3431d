"""Running the `dorl` command in a real subprocess, for the CLI smoke tests."""

import os
import subprocess
import sys
from pathlib import Path


def dorl(*args, check=True, timeout=240):
    proc = subprocess.run(
        [sys.executable, "-m", "dorl_runtime", *args], capture_output=True, text=True, timeout=timeout
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"dorl {' '.join(args)} exited {proc.returncode}:\n{proc.stderr}")
    return proc


def processes_mentioning(marker: str) -> list[int]:
    """Pids (not this one, not zombies) whose command line contains `marker`, e.g. a test's
    unique dataset or output path: what a test left running."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (d / "stat").read_text().split()[2]
        except OSError:
            continue
        if marker in cmd and state != "Z":
            pids.append(int(d.name))
    return pids


def running_swarm(dataset, agents: int, cfg):
    """A real swarm (router + agent processes) over `dataset`'s first `agents` agents, up for a
    module's tests: yields (Swarm, its event loop) and takes it all down, even on failure."""
    import asyncio

    # the orchestrator loads Zenoh: paid by the modules that form a swarm, not by every CLI test
    from dorl_runtime.swarm.orchestrator import Swarm
    from dorl_runtime.swarm.spec import SwarmSpec

    loop = asyncio.new_event_loop()
    sw = Swarm(SwarmSpec(str(dataset), list(range(agents)), cfg, ready_timeout_s=60, run_timeout_s=60))
    try:
        loop.run_until_complete(sw.__aenter__())
        yield sw, loop
    finally:
        loop.run_until_complete(sw.__aexit__(None, None, None))
        loop.close()
