"""Seeded, declarative fault plans (TOML), resolved to concrete actions before a swarm starts.

    seed = 7                      # draws the `random` agents; same seed, same victims
    [[fault]]
    action = "kill"               # kill | freeze | unfreeze | partition | heal | delay | loss | clear | restart
    at_iteration = 5              # when the root reports this iteration of the run (or at_s)
    run = 0                       # which run of `--runs` (default 0)
    agents = [3]                  # named agents, "root" for the tree's root at that moment, or
    random = 1                    # this many agents drawn with the plan's seed
    duration_s = 2.0              # optional: undo after this long (unfreeze, heal, clear, restart)
    delay_ms = 50                 # delay: extra one-way delay per direction
    loss_pct = 10                 # loss: % of frames dropped per direction

Kill and freeze use signals on the agent process; partition, delay and loss act on the agent's
veth link and need the swarm to run on network namespaces (`dorl swarm up --netns`, implied by
a plan that uses them): partition sets the link down, delay and loss use `tc netem`, or — on a
kernel without netem — a delaying relay and a classic-BPF random-drop classifier (netns.py,
relay.py).
"""

from __future__ import annotations

import random
import tomllib
from dataclasses import dataclass
from pathlib import Path

ACTIONS = ("kill", "freeze", "unfreeze", "partition", "heal", "delay", "loss", "clear", "restart")
NETWORK_ACTIONS = ("partition", "heal", "delay", "loss", "clear")
UNDO = {"freeze": "unfreeze", "partition": "heal", "delay": "clear", "loss": "clear", "kill": "restart"}
_KEYS = {"action", "at_s", "at_iteration", "run", "agents", "random", "duration_s", "delay_ms", "loss_pct"}


class FaultPlanError(ValueError):
    """The plan file is wrong; the message names the fault and the field."""


@dataclass(frozen=True, slots=True)
class Fault:
    action: str
    run: int = 0
    at_s: float | None = None
    at_iteration: int | None = None
    agents: tuple[int | str, ...] = ()  # resolved ids, or "root"
    delay_ms: float = 0.0
    loss_pct: float = 0.0
    duration_s: float | None = None  # undone (UNDO[action]) this long after it was applied
    index: int = 0  # position in the plan, for reports

    @property
    def needs_netns(self) -> bool:
        return self.action in NETWORK_ACTIONS

    def describe(self) -> str:
        when = f"iteration {self.at_iteration}" if self.at_iteration is not None else f"t={self.at_s}s"
        return f"{self.action} {list(self.agents)} at {when} of run {self.run}"


@dataclass(frozen=True, slots=True)
class FaultPlan:
    seed: int = 0
    faults: tuple[Fault, ...] = ()

    @property
    def needs_netns(self) -> bool:
        return any(f.needs_netns for f in self.faults)

    def for_run(self, run: int) -> list[Fault]:
        return [f for f in self.faults if f.run == run]


def _num(raw: dict, key: str, where: str, lo: float, hi: float, integer: bool = False):
    value = raw.get(key)
    if value is None:
        return None
    ok = isinstance(value, int) if integer else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok or not lo <= value <= hi:
        kind = "an integer" if integer else "a number"
        raise FaultPlanError(f"{where}: {key} = {value!r} must be {kind} in [{lo}, {hi}]")
    return value


def parse_plan(data: dict, agents: list[int], source: str = "<plan>") -> FaultPlan:
    """Validate a plan and draw its random victims among `agents` with the plan's seed."""
    seed = data.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise FaultPlanError(f"{source}: seed = {seed!r} must be a non-negative integer")
    unknown = set(data) - {"seed", "fault"}
    if unknown:
        raise FaultPlanError(f"{source}: unknown top-level field(s) {sorted(unknown)}; use seed and [[fault]]")
    raw_faults = data.get("fault", [])
    if not isinstance(raw_faults, list):
        raise FaultPlanError(f"{source}: faults are written as [[fault]] tables")
    rng = random.Random(seed)
    out: list[Fault] = []
    for i, raw in enumerate(raw_faults):
        where = f"{source}: fault #{i + 1}"
        if not isinstance(raw, dict):
            raise FaultPlanError(f"{where}: must be a table")
        extra = set(raw) - _KEYS
        if extra:
            raise FaultPlanError(f"{where}: unknown field(s) {sorted(extra)}; allowed: {sorted(_KEYS)}")
        action = raw.get("action")
        if action not in ACTIONS:
            raise FaultPlanError(f"{where}: action = {action!r}; choose one of {', '.join(ACTIONS)}")
        at_s = _num(raw, "at_s", where, 0, 86_400)
        at_it = _num(raw, "at_iteration", where, 0, 1_000_000, integer=True)
        if (at_s is None) == (at_it is None):
            raise FaultPlanError(f"{where}: give exactly one of at_s or at_iteration")
        run = _num(raw, "run", where, 0, 1_000_000, integer=True) or 0
        named = raw.get("agents", [])
        count = _num(raw, "random", where, 1, len(agents), integer=True)
        if not isinstance(named, list):
            raise FaultPlanError(f"{where}: agents must be a list of ids (or \"root\")")
        if bool(named) == (count is not None):
            raise FaultPlanError(f"{where}: give exactly one of agents = [...] or random = N")
        resolved: list[int | str] = []
        for a in named:
            if a == "root":
                resolved.append("root")
            elif isinstance(a, int) and not isinstance(a, bool) and a in agents:
                resolved.append(a)
            else:
                raise FaultPlanError(f"{where}: agent {a!r} is not one of the swarm's ids {agents[:8]}…")
        if count is not None:
            resolved = sorted(rng.sample(sorted(agents), count))
        delay = _num(raw, "delay_ms", where, 0, 60_000) or 0.0
        loss = _num(raw, "loss_pct", where, 0, 100) or 0.0
        if action == "delay" and delay <= 0:
            raise FaultPlanError(f"{where}: a delay fault needs delay_ms > 0")
        if action == "loss" and loss <= 0:
            raise FaultPlanError(f"{where}: a loss fault needs loss_pct > 0")
        duration = _num(raw, "duration_s", where, 0, 86_400)
        if duration is not None and action not in UNDO:
            raise FaultPlanError(f"{where}: duration_s has no meaning for {action}")
        out.append(Fault(action, run, at_s, at_it, tuple(resolved), float(delay), float(loss),
                         None if duration is None else float(duration), i))
    return FaultPlan(seed, tuple(out))


def load_plan(path: str | Path, agents: list[int]) -> FaultPlan:
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as err:
        raise FaultPlanError(f"cannot read fault plan {p}: {err.strerror}") from None
    except tomllib.TOMLDecodeError as err:
        raise FaultPlanError(f"{p}: not valid TOML: {err}") from None
    return parse_plan(data, agents, str(p))
