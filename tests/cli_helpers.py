"""Running the `dorl` command in a real subprocess, for the CLI smoke tests."""

import subprocess
import sys


def dorl(*args, check=True, timeout=240):
    proc = subprocess.run(
        [sys.executable, "-m", "dorl_runtime", *args], capture_output=True, text=True, timeout=timeout
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"dorl {' '.join(args)} exited {proc.returncode}:\n{proc.stderr}")
    return proc
