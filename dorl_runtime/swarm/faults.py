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

A flying swarm's plan (`dorl swarm fly --faults`, `parse_plan(..., flying=True)`) has the same
actions and targets, timed by episode instead of run:

    episode = 0                   # which episode of `--seeds` (default 0)
    at_period = 1                 # when the first drone reports it has landed period 0 (0: right
                                  # after the episode command), or at_s: seconds into the episode
    agents = [2] | ["world"]      # drones, or the world service (kill, freeze, unfreeze, restart)
    agents = ["learner"]          # a training swarm's learner service (`dorl swarm train --faults`):
                                  # every action; kill and freeze need duration_s (or use restart)

`run` and `at_iteration` belong to `swarm up` plans and `episode` and `at_period` to `swarm fly`
plans; each is refused in the other, naming the fault and the field. What the times mean and
how a fault lands on a flying swarm: swarm/fly_faults.py.
"""

from __future__ import annotations

import random
import tomllib
from dataclasses import dataclass
from pathlib import Path

ACTIONS = ("kill", "freeze", "unfreeze", "partition", "heal", "delay", "loss", "clear", "restart")
NETWORK_ACTIONS = ("partition", "heal", "delay", "loss", "clear")
UNDO = {"freeze": "unfreeze", "partition": "heal", "delay": "clear", "loss": "clear", "kill": "restart"}
_COMMON_KEYS = {"action", "at_s", "agents", "random", "duration_s", "delay_ms", "loss_pct"}
_UP_KEYS = {"run", "at_iteration"}  # a run of `swarm up` and the root's iteration in it
_FLY_KEYS = {"episode", "at_period"}  # an episode of `swarm fly` and the period the drones reached
WORLD = "world"  # a flying swarm's world service as a fault target
WORLD_ACTIONS = ("kill", "freeze", "unfreeze", "restart")  # the world has no link of its own to cut
LEARNER = "learner"  # a training swarm's learner service as a fault target (its own link with --netns)
SERVICES = (WORLD, LEARNER)  # the targets that are services, not drones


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
    episode: int | None = None  # a flying swarm's episode (None: a `swarm up` fault, timed by run)
    at_period: int | None = None  # flying: due when a drone reports it has landed period at_period − 1

    @property
    def needs_netns(self) -> bool:
        return self.action in NETWORK_ACTIONS

    @property
    def flying(self) -> bool:
        return self.episode is not None

    def describe(self) -> str:
        if self.flying:
            when = f"period {self.at_period}" if self.at_period is not None else f"t={self.at_s}s"
            return f"{self.action} {list(self.agents)} at {when} of episode {self.episode}"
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


def parse_plan(data: dict, agents: list[int], source: str = "<plan>", *, flying: bool = False) -> FaultPlan:
    """Validate a plan and draw its random victims among `agents` with the plan's seed; `flying`:
    a `swarm fly` plan (timed by episode, at_period or at_s; the world is a target)."""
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
        _check_fields(raw, where, flying)
        action = raw.get("action")
        if action not in ACTIONS:
            raise FaultPlanError(f"{where}: action = {action!r}; choose one of {', '.join(ACTIONS)}")
        at_s = _num(raw, "at_s", where, 0, 86_400)
        at_step = _num(raw, "at_period" if flying else "at_iteration", where, 0, 1_000_000, integer=True)
        if (at_s is None) == (at_step is None):
            raise FaultPlanError(f"{where}: give exactly one of at_s or {'at_period' if flying else 'at_iteration'}")
        order = _num(raw, "episode" if flying else "run", where, 0, 1_000_000, integer=True) or 0
        resolved = _targets(raw, agents, where, rng, flying)
        delay = _num(raw, "delay_ms", where, 0, 60_000) or 0.0
        loss = _num(raw, "loss_pct", where, 0, 100) or 0.0
        if action == "delay" and delay <= 0:
            raise FaultPlanError(f"{where}: a delay fault needs delay_ms > 0")
        if action == "loss" and loss <= 0:
            raise FaultPlanError(f"{where}: a loss fault needs loss_pct > 0")
        duration = _num(raw, "duration_s", where, 0, 86_400)
        if duration is not None and action not in UNDO:
            raise FaultPlanError(f"{where}: duration_s has no meaning for {action}")
        if WORLD in resolved:
            _check_world_fault(action, duration, where)
        if LEARNER in resolved:
            _check_learner_fault(action, duration, where)
        out.append(Fault(
            action, 0 if flying else order, at_s, None if flying else at_step, tuple(resolved), float(delay),
            float(loss), None if duration is None else float(duration), i,
            episode=order if flying else None, at_period=at_step if flying else None,
        ))
    return FaultPlan(seed, tuple(out))


def _check_fields(raw: dict, where: str, flying: bool) -> None:
    own, other = (_FLY_KEYS, _UP_KEYS) if flying else (_UP_KEYS, _FLY_KEYS)
    misplaced = sorted(set(raw) & other)
    if misplaced:
        fields = f"{' and '.join(misplaced)} {'time' if len(misplaced) > 1 else 'times'}"
        if flying:
            raise FaultPlanError(f"{where}: {fields} a `swarm up` fault (a run and its iterations); a flying "
                                 "swarm's faults are timed by episode and at_period or at_s")
        raise FaultPlanError(f"{where}: {fields} a `swarm fly` fault (an episode and its periods); a `swarm up` "
                             "fault is timed by run and at_iteration or at_s")
    extra = set(raw) - _COMMON_KEYS - own
    if extra:
        raise FaultPlanError(f"{where}: unknown field(s) {sorted(extra)}; allowed: {sorted(_COMMON_KEYS | own)}")


def _targets(raw: dict, agents: list[int], where: str, rng: random.Random, flying: bool) -> list[int | str]:
    """The fault's named targets (ids, "root", and for a flying swarm "world"), or `random` drawn."""
    named = raw.get("agents", [])
    count = _num(raw, "random", where, 1, len(agents), integer=True)
    if not isinstance(named, list):
        raise FaultPlanError(f"{where}: agents must be a list of ids (or \"root\")")
    if bool(named) == (count is not None):
        raise FaultPlanError(f"{where}: give exactly one of agents = [...] or random = N")
    if count is not None:
        return sorted(rng.sample(sorted(agents), count))
    resolved: list[int | str] = []
    for a in named:
        if a == "root" or (flying and a in SERVICES):
            resolved.append(a)
        elif isinstance(a, int) and not isinstance(a, bool) and a in agents:
            resolved.append(a)
        else:
            extra = ", \"root\" or \"world\" (\"learner\" in a training swarm)" if flying else " or \"root\""
            raise FaultPlanError(f"{where}: agent {a!r} is not one of the swarm's ids {agents[:8]}…{extra}")
    return resolved


def _check_world_fault(action: str, duration: float | None, where: str) -> None:
    if action not in WORLD_ACTIONS:
        raise FaultPlanError(f"{where}: the world service takes {', '.join(WORLD_ACTIONS)}, not {action} "
                             "(it runs beside the router, on no link of its own)")
    if action in ("kill", "freeze") and duration is None:
        raise FaultPlanError(f"{where}: {action} of the world needs duration_s (or use restart): without "
                             "the world no period can close and no episode end")


def _check_learner_fault(action: str, duration: float | None, where: str) -> None:
    if action in ("kill", "freeze") and duration is None:
        raise FaultPlanError(f"{where}: {action} of the learner needs duration_s (or use restart): without "
                             "the learner the run never learns from its last episodes")


def load_plan(path: str | Path, agents: list[int], *, flying: bool = False) -> FaultPlan:
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as err:
        raise FaultPlanError(f"cannot read fault plan {p}: {err.strerror}") from None
    except tomllib.TOMLDecodeError as err:
        raise FaultPlanError(f"{p}: not valid TOML: {err}") from None
    return parse_plan(data, agents, str(p), flying=flying)
