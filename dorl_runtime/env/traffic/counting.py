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
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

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
    """A rich progress bar over simulated minutes on a terminal; None otherwise."""
    console = Console(stderr=True)
    if enabled and console.is_terminal:
        return Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
            TextColumn("sim min"), TimeRemainingColumn(), console=console, transient=False,
        )
    return None


def check_timing(step_length: float, warmup_min: float) -> None:
    """Refuse a step length or warm-up that is not whole steps, before anything is built or run."""
    _step_counts(step_length, warmup_min * 60.0, 1)


def _step_counts(step_length: float, warmup_s: float, minutes: int) -> tuple[int, int]:
    """(steps per counted minute, warm-up steps), refusing timings that are not whole steps."""
    if not 0 < step_length <= 1.0:  # also refuses nan
        raise TestbedError(f"step length {step_length} s: must be in (0, 1] (SPEC §2)")
    if not math.isfinite(warmup_s):
        raise TestbedError(f"warm-up {warmup_s / 60.0} min: must be a finite number")
    steps_per_min = 60.0 / step_length
    if abs(steps_per_min - round(steps_per_min)) > 1e-9:
        raise TestbedError(f"step length {step_length} s: 60 s must be a whole number of steps")
    warm_steps = warmup_s / step_length
    if warmup_s < 0 or abs(warm_steps - round(warm_steps)) > 1e-9:
        raise TestbedError(f"warm-up {warmup_s} s: must be ≥ 0 and a whole number of steps")
    if minutes < 1:
        raise TestbedError(f"minutes to count must be ≥ 1, got {minutes}")
    return int(round(steps_per_min)), int(round(warm_steps))


def _start_sumo(libsumo, sumo_args: Sequence[str], step_length: float, seed: int | None, start_log: Path,
                error_log: Path, label: str) -> None:
    """Start SUMO in this process; a refusal becomes a TestbedError carrying SUMO's own error lines."""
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


class _Tally:
    """What the steps show, reduced as they come: distinct vehicles per cell and counted minute,
    and the vehicles entering the window."""

    def __init__(self, libsumo, window: Window, minutes: int, warm_steps: int, steps_per_min: int) -> None:
        self.sumo, self.window, self.ncells = libsumo, window, window.cells
        self.position = libsumo.constants.VAR_POSITION
        self.warm_steps, self.steps_per_min = warm_steps, steps_per_min
        self.counts = np.zeros((minutes, self.ncells), dtype=np.int32)
        self.entries = np.zeros(minutes, dtype=np.int32)
        self.ids: dict[str, int] = {}
        self.was_inside = np.zeros(1024, dtype=bool)  # by vehicle number: inside the window last step
        self.prev_inside = np.zeros(0, dtype=np.int64)
        self.minute_keys: list[np.ndarray] = []
        self.minute_entered: list[np.ndarray] = []
        self.last_dep_minute = -1
        self.departed = self.teleports = 0
        self.done_minutes = 0

    def observe(self, step: int) -> None:
        """Read the state after `step`: new departures, every vehicle's cell, who entered."""
        new = self._subscribe_departed()
        num, cell = self._cells()
        inside = cell >= 0
        now_inside = num[inside]
        if len(self.ids) > self.was_inside.size:
            self.was_inside = np.concatenate([self.was_inside, np.zeros(max(len(self.ids), self.was_inside.size),
                                                                        dtype=bool)])
        entered = now_inside[~self.was_inside[now_inside]]
        self.was_inside[self.prev_inside] = False
        self.was_inside[now_inside] = True
        self.prev_inside = now_inside
        if step >= self.warm_steps:
            self._count(step, now_inside * self.ncells + cell[inside], entered, bool(new))

    def _subscribe_departed(self) -> tuple[str, ...]:
        """One position subscription per departed vehicle, for its whole trip."""
        sim = self.sumo.simulation
        new = sim.getDepartedIDList()
        for vid in new:
            self.sumo.vehicle.subscribe(vid, (self.position,))
            self.ids[vid] = len(self.ids)
        self.departed += len(new)
        self.teleports += sim.getStartingTeleportNumber()
        return new

    def _cells(self) -> tuple[np.ndarray, np.ndarray]:
        """(vehicle numbers, their cells or −1 outside the window) from one subscription read."""
        res = self.sumo.vehicle.getAllSubscriptionResults()
        n = len(res)
        num = np.fromiter(map(self.ids.__getitem__, res), dtype=np.int64, count=n)
        xy = np.fromiter(chain.from_iterable(r[self.position] for r in res.values()), dtype=np.float64, count=2 * n)
        return num, self.window.cell_of(xy.reshape(n, 2))

    def _count(self, step: int, keys: np.ndarray, entered: np.ndarray, departures: bool) -> None:
        m = (step - self.warm_steps) // self.steps_per_min
        self.minute_keys.append(keys)
        self.minute_entered.append(entered)
        if departures:
            self.last_dep_minute = m
        if (step - self.warm_steps + 1) % self.steps_per_min == 0:  # the minute's last step
            unique = np.unique(np.concatenate(self.minute_keys))
            self.counts[m] = np.bincount(unique % self.ncells, minlength=self.ncells)
            self.entries[m] = np.unique(np.concatenate(self.minute_entered)).size
            self.minute_keys.clear()
            self.minute_entered.clear()
            self.done_minutes = m + 1


class _Reporter:
    """Progress of a run: a bar on a terminal, else about ten log lines (none for short runs)."""

    def __init__(self, enabled: bool, label: str, total_steps: int, steps_per_min: int) -> None:
        self.enabled, self.label = enabled, label
        self.total_steps, self.steps_per_min = total_steps, steps_per_min
        self.bar = _progress(enabled)
        self.task = self.bar.add_task(label, total=math.ceil(total_steps / steps_per_min)) if self.bar else None
        # log lines only for runs of two simulated hours and more (not tests, not tiny scenarios)
        self.every = max(1, total_steps // 10) if total_steps >= 120 * steps_per_min else 0

    def start(self) -> None:
        if self.bar:
            self.bar.start()

    def minute(self, step: int) -> None:
        if self.bar:
            self.bar.update(self.task, completed=step // self.steps_per_min)

    def step(self, step: int) -> None:
        if self.bar is None and self.enabled and self.every and step % self.every == 0:
            log.info("simulating", scenario=self.label, sim_minutes=step // self.steps_per_min,
                     of=self.total_steps // self.steps_per_min)

    def finish(self) -> None:
        """The run reached its last step: the bar shows every minute done (the loop's last step
        is one before the next minute boundary, so `minute` never reports the last one)."""
        if self.bar:
            self.bar.update(self.task, completed=self.bar.tasks[0].total)

    def stop(self) -> None:
        if self.bar:
            self.bar.stop()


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
    import libsumo  # libsumo: 0.4 s of import, and `dorl` loads this module for every command

    steps_per_min, warm_steps = _step_counts(step_length, warmup_s, minutes)
    total_steps = warm_steps + minutes * steps_per_min
    emptied = False
    with tempfile.TemporaryDirectory(prefix="dorl-sumo-") as tmp:
        error_log = Path(tmp) / "errors.log"
        _start_sumo(libsumo, sumo_args, step_length, seed, Path(tmp) / "start.log", error_log, label)
        tally = _Tally(libsumo, window, minutes, warm_steps, steps_per_min)
        report = _Reporter(progress, label, total_steps, steps_per_min)
        wall0 = time.perf_counter()
        step = 0
        try:
            report.start()
            # State after step k is at simulated offset k·dt; offset warm-up..warm-up+60 is minute 0.
            # Step 0 (the begin time, before any step) holds no vehicles, so stepping starts at k = 1.
            for step in range(1, total_steps):
                libsumo.simulationStep()
                tally.observe(step)
                if step % steps_per_min == 0:
                    report.minute(step)
                    if stop_when_empty and libsumo.simulation.getMinExpectedNumber() == 0:
                        emptied = True
                        break
                report.step(step)
            else:
                report.finish()
        except (libsumo.TraCIException, libsumo.FatalTraCIError) as err:
            detail = _sumo_errors(error_log) or str(err)
            raise TestbedError(f"{label}: SUMO failed at simulated second {step * step_length:g}: {detail}") from None
        finally:
            report.stop()
            with contextlib.suppress(Exception):
                libsumo.close()
        wall = time.perf_counter() - wall0
    if emptied and step < warm_steps + steps_per_min:
        raise TestbedError(f"{label}: the scenario has no vehicles left before the first counted minute "
                           f"(warm-up {warmup_s:g} s); shorten the warm-up")
    done = tally.done_minutes
    return CountResult(
        counts=tally.counts[:done], entries=tally.entries[:done], minutes=done,
        last_departure_minute=min(tally.last_dep_minute, done - 1), emptied=emptied, departed=tally.departed,
        teleports=tally.teleports, sim_seconds=step * step_length, wall_seconds=wall,
    )
