"""The SUMO command-line tools shipped by the `eclipse-sumo` wheel (netgenerate, netconvert, duarouter)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import sumo  # the eclipse-sumo wheel: SUMO's binaries and XML schemas

from dorl_runtime.env.traffic.testbed import TestbedError


def sumo_home() -> Path:
    return Path(sumo.SUMO_HOME)


def sumo_version() -> str:
    import libsumo  # libsumo: 0.4 s of import, and `dorl` loads this module for every command

    return str(libsumo.getVersion()[1])


def run_tool(name: str, args: list[str], cwd: Path) -> str:
    """Run bin/<name> with `args`; a failure becomes a TestbedError carrying SUMO's error lines."""
    home = sumo_home()
    exe = home / "bin" / name
    if not exe.exists():
        raise TestbedError(f"SUMO tool {exe} is missing from the eclipse-sumo installation")
    env = dict(os.environ, SUMO_HOME=str(home))  # the tools look up their XML schemas there
    proc = subprocess.run([str(exe), *args], cwd=cwd, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        errors = [ln for ln in (proc.stderr + proc.stdout).splitlines() if ln.startswith("Error")]
        detail = "; ".join(errors) or (proc.stderr or proc.stdout).strip()[-500:]
        raise TestbedError(f"{name} failed (exit {proc.returncode}): {detail}")
    return proc.stdout
