"""What the orchestrator tells agents on `ctl`, defined once for the side that sends and the side
that reads it.

    {"cmd": "stop"}                       leave the swarm
    {"cmd": "status"}                     report the current view again
    {"cmd": "run", "run": R, "mode": "tree" | "all-to-all", "warm": bool,
     "epos": {"global_cost", "local_cost", "alpha", "beta", "iterations", "children", "seed",
              "timeout", "converge_after", "arithmetic", "all_sparse"}}

`RunCommand` is the run command: `to_map()` on the orchestrator, `from_map()` on every agent.
A map that is not a valid run command is refused with `EnvelopeRejected("bad-body", ...)` whose
detail names the field, so an agent counts it and carries on.
"""

from __future__ import annotations

from dataclasses import dataclass

from dorl_runtime.agent.envelope import EnvelopeRejected
from dorl_runtime.epos.problem import EposConfig

CTL_SENDER = "ctl"  # the envelope sender of every control message
MODES = ("tree", "all-to-all")


@dataclass(frozen=True, slots=True)
class RunCommand:
    run: int
    epos: EposConfig
    mode: str = "tree"
    warm: bool = True  # survivors keep their selections across a repair (else they re-select)
    # Agreed for the run (the orchestrator gathers every agent's plan kind) so that all agents
    # decide with one cost model; None when not every agent has reported its kind.
    all_sparse: bool | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode {self.mode!r}: choose one of {', '.join(MODES)}")

    def to_map(self) -> dict:
        e = self.epos
        return {"cmd": "run", "run": self.run, "mode": self.mode, "warm": self.warm, "epos": {
            "global_cost": e.global_cost, "local_cost": e.local_cost,
            # one weight, or one per agent in dataset order (each agent takes its own)
            "alpha": _weight_to_map(e.alpha), "beta": _weight_to_map(e.beta),
            "iterations": e.iterations, "children": e.children, "seed": e.seed,
            "timeout": e.timeout, "converge_after": e.converge_after, "arithmetic": e.arithmetic,
            "all_sparse": self.all_sparse,
        }}

    @classmethod
    def from_map(cls, body: dict) -> RunCommand:
        if body.get("cmd") != "run":
            raise _bad(f"cmd {body.get('cmd')!r:.20} is not 'run'")
        run = _required(body, "run", int)
        epos = _required(body, "epos", dict)
        mode = body.get("mode", "tree")
        if mode not in MODES:
            raise _bad(f"mode {mode!r:.20}: choose one of {', '.join(MODES)}")
        warm = body.get("warm", True)
        if not isinstance(warm, bool):
            raise _bad("warm must be true or false")
        all_sparse = epos.get("all_sparse")
        if all_sparse is not None and not isinstance(all_sparse, bool):
            raise _bad("epos.all_sparse must be true, false or nil")
        return cls(run, _epos_config(epos), mode, warm, all_sparse)


def _epos_config(obj: dict) -> EposConfig:
    """The EPOS options of a run command (the names of `dorl epos run`)."""
    for name, typ in (("global_cost", str), ("local_cost", str), ("iterations", int), ("children", int),
                      ("seed", int)):
        _required(obj, name, typ, prefix="epos.")
    arithmetic = obj.get("arithmetic", "auto")
    if not isinstance(arithmetic, str):
        raise _bad("epos.arithmetic must be a string")
    timeout = _optional_number(obj, "timeout")
    converge_after = obj.get("converge_after")
    if converge_after is not None and not _is_int(converge_after):
        raise _bad("epos.converge_after must be an integer or nil")
    try:
        return EposConfig(
            global_cost=obj["global_cost"], local_cost=obj["local_cost"],
            alpha=_weight_from_map(obj, "alpha"), beta=_weight_from_map(obj, "beta"),
            iterations=obj["iterations"], children=obj["children"], seed=obj["seed"],
            timeout=float(timeout) if timeout else None,  # 0 and nil both mean "no timeout given"
            converge_after=converge_after, arithmetic=arithmetic,
        )
    except (ValueError, TypeError) as err:
        raise _bad(f"epos options: {err}") from None


def _weight_to_map(value: float | tuple[float, ...]) -> float | list[float]:
    return list(value) if isinstance(value, tuple) else float(value)


def _weight_from_map(obj: dict, name: str) -> float | tuple[float, ...]:
    value = obj.get(name, 0.0)
    if isinstance(value, list) and value and all(_is_number(v) for v in value):
        return tuple(float(v) for v in value)
    if _is_number(value):
        return float(value)
    raise _bad(f"epos.{name} must be a number or a list of numbers")


def _required(obj: dict, name: str, typ: type, prefix: str = ""):
    value = obj.get(name)
    if not (_is_int(value) if typ is int else isinstance(value, typ)):
        raise _bad(f"{prefix}{name} missing or not {typ.__name__}")
    return value


def _optional_number(obj: dict, name: str) -> float | int | None:
    value = obj.get(name)
    if value is not None and not _is_number(value):
        raise _bad(f"epos.{name} must be a number or nil")
    return value


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _bad(detail: str) -> EnvelopeRejected:
    return EnvelopeRejected("bad-body", detail)
