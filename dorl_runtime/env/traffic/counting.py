"""Run a SUMO scenario through libsumo and count distinct vehicles per cell and minute.

Counting rule (SPEC §2): counted minute m covers simulated times [warm-up + 60m, warm-up + 60m + 60)
after the simulation's begin; a vehicle counts once in cell n for minute m if its position
(SUMO's vehicle position, the front bumper) lies in cell n after any simulation step of that minute.

Speed: every departed vehicle gets one VAR_POSITION subscription (one python call per vehicle for
its whole trip); each step then needs a single getAllSubscriptionResults() and numpy for the rest.
Per minute the (vehicle, cell) keys of its steps are de-duplicated with np.unique.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from itertools import chain
from pathlib import Path

import numpy as np

from dorl_runtime.env.traffic.testbed import TestbedError
from dorl_runtime.env.traffic.window import Window
from dorl_runtime.logs import get_logger

log = get_logger("dorl.traffic")


@dataclass(frozen=True)
class CountResult:
    counts: np.ndarray  # (minutes, cells) int32: distinct vehicles per cell-minute
    entries: np.ndarray  # (minutes,) int32: distinct vehicles entering the window per minute
    minutes: int  # complete counted minutes
    last_departure_minute: int  # last counted minute in which a vehicle departed (−1: none)
    emptied: bool  # the scenario ran out of vehicles before the requested minutes
    departed: int  # vehicles that departed during the whole run (warm-up included)
    teleports: int  # vehicles SUMO teleported (jams), a quality hint for the scenario
    sim_seconds: float
    wall_seconds: float

    @property
    def sim_minutes_per_s(self) -> float:
        return self.sim_seconds / 60.0 / max(self.wall_seconds, 1e-9)


@contextlib.contextmanager
def _stderr_to(path: Path) -> Iterator[None]:
    """Point file descriptor 2 at `path`: SUMO's C++ code prints its errors there, not to Python."""
    sys.stderr.flush()
    saved = os.dup(2)
    with open(path, "ab") as fh:
        os.dup2(fh.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)


def _sumo_errors(*paths: Path) -> str:
    """SUMO's own 'Error: ...' lines from its logs, joined into one line."""
    lines: list[str] = []
    for p in paths:
        try:
            text = p.read_text(errors="replace")
        except OSError:
            continue
        lines += [ln.strip() for ln in text.splitlines() if ln.strip().startswith("Error")]
    return "; ".join(dict.fromkeys(lines))[:800]


def _progress(enabled: bool):
    """A rich progress bar over simulated minutes on a terminal; periodic log lines otherwise."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    console = Console(stderr=True)
    if enabled and console.is_terminal:
        return Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
            TextColumn("sim min"), TimeRemainingColumn(), console=console, transient=False,
        )
    return None


def count_vehicles(
    sumo_args: Sequence[str],
    window: Window,
    *,
    warmup_s: float,
    minutes: int,
    step_length: float = 1.0,
    seed: int | None = None,
    stop_when_empty: bool = False,
    label: str = "scenario",
    progress: bool = True,
) -> CountResult:
    """Simulate warm-up + `minutes` and return per-minute cell counts.

    `sumo_args` are the scenario's input options (e.g. ["-n", net, "-r", routes] or ["-c", cfg]).
    With `stop_when_empty` the run ends early once SUMO expects no more vehicles (a scenario
    shorter than asked); only complete minutes are returned.
    """
    import libsumo

    if not 0 < step_length <= 1.0:
        raise TestbedError(f"step length {step_length} s: must be in (0, 1] (SPEC §2)")
    steps_per_min = 60.0 / step_length
    if abs(steps_per_min - round(steps_per_min)) > 1e-9:
        raise TestbedError(f"step length {step_length} s: 60 s must be a whole number of steps")
    steps_per_min = int(round(steps_per_min))
    warm_steps = warmup_s / step_length
    if warmup_s < 0 or abs(warm_steps - round(warm_steps)) > 1e-9:
        raise TestbedError(f"warm-up {warmup_s} s: must be ≥ 0 and a whole number of steps")
    warm_steps = int(round(warm_steps))
    if minutes < 1:
        raise TestbedError(f"minutes to count must be ≥ 1, got {minutes}")

    ncells = window.cells
    VP = libsumo.constants.VAR_POSITION
    with tempfile.TemporaryDirectory(prefix="dorl-sumo-") as tmp:
        start_log = Path(tmp) / "start.log"
        error_log = Path(tmp) / "errors.log"
        cmd = ["sumo", *sumo_args, "--step-length", f"{step_length:g}", "--no-step-log", "--no-warnings",
               "--duration-log.disable", "--error-log", str(error_log)]
        if seed is not None:
            cmd += ["--seed", str(int(seed))]
        if libsumo.simulation.isLoaded():  # a previous run in this process died without closing
            libsumo.close()
        try:
            with _stderr_to(start_log):
                libsumo.start(cmd)
        except Exception as err:  # libsumo raises TraCIException / FatalTraCIError with a terse text
            detail = _sumo_errors(start_log, error_log) or str(err)
            with contextlib.suppress(Exception):
                libsumo.close()
            raise TestbedError(f"{label}: SUMO rejected the scenario: {detail}") from None

        counts = np.zeros((minutes, ncells), dtype=np.int32)
        entries = np.zeros(minutes, dtype=np.int32)
        ids: dict[str, int] = {}
        was_inside = np.zeros(1024, dtype=bool)  # by vehicle number: inside the window last step
        prev_inside = np.zeros(0, dtype=np.int64)
        minute_keys: list[np.ndarray] = []
        minute_entered: list[np.ndarray] = []
        last_dep_minute = -1
        departed = teleports = 0
        done_minutes = 0
        emptied = False
        total_steps = warm_steps + minutes * steps_per_min
        bar = _progress(progress)
        task = bar.add_task(label, total=math.ceil(total_steps / steps_per_min)) if bar else None
        # without a terminal: about ten log lines, and none for short runs (tests, tiny scenarios)
        report_every = max(1, total_steps // 10) if total_steps >= 120 * steps_per_min else 0
        wall0 = time.perf_counter()
        step = 0
        try:
            if bar:
                bar.start()
            # State after step k is at simulated offset k·dt; offset warm-up..warm-up+60 is minute 0.
            # Step 0 (the begin time, before any step) holds no vehicles, so stepping starts at k = 1.
            for step in range(1, total_steps):
                libsumo.simulationStep()
                new = libsumo.simulation.getDepartedIDList()
                for vid in new:
                    libsumo.vehicle.subscribe(vid, (VP,))
                    ids[vid] = len(ids)
                departed += len(new)
                teleports += libsumo.simulation.getStartingTeleportNumber()
                res = libsumo.vehicle.getAllSubscriptionResults()
                n = len(res)
                num = np.fromiter(map(ids.__getitem__, res), dtype=np.int64, count=n)
                xy = np.fromiter(chain.from_iterable(r[VP] for r in res.values()), dtype=np.float64, count=2 * n)
                cell = window.cell_of(xy.reshape(n, 2))
                inside = cell >= 0
                now_inside = num[inside]
                if len(ids) > was_inside.size:
                    was_inside = np.concatenate([was_inside, np.zeros(max(len(ids), was_inside.size), dtype=bool)])
                entered = now_inside[~was_inside[now_inside]]
                was_inside[prev_inside] = False
                was_inside[now_inside] = True
                prev_inside = now_inside
                if step >= warm_steps:
                    m = (step - warm_steps) // steps_per_min
                    minute_keys.append(now_inside * ncells + cell[inside])
                    minute_entered.append(entered)
                    if new:
                        last_dep_minute = m
                    if (step - warm_steps + 1) % steps_per_min == 0:  # the minute's last step
                        keys = np.unique(np.concatenate(minute_keys))
                        counts[m] = np.bincount(keys % ncells, minlength=ncells)
                        entries[m] = np.unique(np.concatenate(minute_entered)).size
                        minute_keys.clear()
                        minute_entered.clear()
                        done_minutes = m + 1
                if step % steps_per_min == 0:
                    if bar:
                        bar.update(task, completed=step // steps_per_min)
                    if stop_when_empty and libsumo.simulation.getMinExpectedNumber() == 0:
                        emptied = True
                        break
                if bar is None and progress and report_every and step % report_every == 0:
                    log.info("simulating", scenario=label, sim_minutes=step // steps_per_min,
                             of=total_steps // steps_per_min)
        except (libsumo.TraCIException, libsumo.FatalTraCIError) as err:
            detail = _sumo_errors(error_log) or str(err)
            raise TestbedError(f"{label}: SUMO failed at simulated second {step * step_length:g}: {detail}") from None
            if bar and not emptied:
                bar.update(task, completed=math.ceil(total_steps / steps_per_min))
        finally:
            if bar:
                bar.stop()
            with contextlib.suppress(Exception):
                libsumo.close()
        wall = time.perf_counter() - wall0
    if emptied and step < warm_steps + steps_per_min:
        raise TestbedError(f"{label}: the scenario has no vehicles left before the first counted minute "
                           f"(warm-up {warmup_s:g} s); shorten the warm-up")
    return CountResult(
        counts=counts[:done_minutes], entries=entries[:done_minutes], minutes=done_minutes,
        last_departure_minute=min(last_dep_minute, done_minutes - 1), emptied=emptied, departed=departed,
        teleports=teleports, sim_seconds=step * step_length, wall_seconds=wall,
    )
