"""One run of a benchmark script on another checkout's code, in a fresh process: what the
`--compare CHECKOUT` modes of bench_train.py and bench_epos.py alternate with this checkout's."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path


def run_json(script: str | Path, root: Path, argv: list[str], name: str) -> dict:
    """`python SCRIPT ARGV --json` importing `dorl_runtime` from `root` (PYTHONPATH comes before
    the installed package, and spawned workers inherit it, so both versions measure alike); the
    last JSON line it printed. SystemExit naming the run and its checkout when it fails."""
    cmd = [sys.executable, str(Path(script).resolve()), *argv, "--json"]
    out = subprocess.run(cmd, cwd=root, env={**os.environ, "PYTHONPATH": str(root)}, capture_output=True, text=True)
    line = next((l for l in reversed(out.stdout.splitlines()) if l.startswith("{")), None)
    if out.returncode or line is None:
        raise SystemExit(f"{name} run failed ({root}):\n{out.stderr[-2000:]}")
    return json.loads(line)


def versions(compare: str | Path, script: str | Path) -> dict[str, Path]:
    """{"before": the other checkout, "after": the one holding `script`}; SystemExit when the
    other folder holds no `dorl_runtime` package."""
    other = Path(compare).resolve()
    if not (other / "dorl_runtime" / "__init__.py").is_file():
        raise SystemExit(f"{other}: no dorl_runtime package there (a checkout of this repository?)")
    return {"before": other, "after": Path(script).resolve().parents[1]}
