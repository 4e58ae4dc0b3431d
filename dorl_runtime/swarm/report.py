"""What one swarm run reports (`RunReport`, `FaultRecord`) and its readable form.

The `--json` output of `dorl swarm up` is `RunReport.to_json()` per run; `render_text` is the
table a person reads.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TextIO

from dorl_runtime.swarm.faults import Fault


@dataclass
class FaultRecord:
    fault: Fault
    targets: list[int]
    applied_t: float | None = None
    undone_t: float | None = None
    skipped: str | None = None
    detect_s: float | None = None
    resume_s: float | None = None
    repair_s: float | None = None
    epoch: int | None = None  # the view epoch in which the survivors noticed this fault
    method: str | None = None  # how a network fault was made: netem, bpf-loss, relay, link-down

    def to_json(self) -> dict:
        return {
            "action": self.fault.action, "agents": self.targets, "plan_index": self.fault.index,
            "at_s": self.fault.at_s, "at_iteration": self.fault.at_iteration,
            "applied": self.applied_t is not None, "skipped": self.skipped, "method": self.method,
            "detect_s": self.detect_s, "resume_s": self.resume_s, "repair_s": self.repair_s,
        }


@dataclass
class RunReport:
    run: int
    completed: bool = False
    global_cost: list[float] = field(default_factory=list)
    local_cost: list[float] = field(default_factory=list)
    unfairness: list[float] = field(default_factory=list)
    iteration_t: list[float] = field(default_factory=list)
    epochs: list[int] = field(default_factory=list)
    selected: list[list[int]] = field(default_factory=list)
    final: dict[int, int] = field(default_factory=dict)
    survivors: list[int] = field(default_factory=list)
    messages: int = 0
    bytes: int = 0
    messages_by_phase: dict[str, list[int]] = field(default_factory=dict)
    messages_by_iteration: dict[int, list[int]] = field(default_factory=dict)
    per_agent: dict[int, dict] = field(default_factory=dict)
    wire_bytes: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0
    iterations_redone: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    faults: list[FaultRecord] = field(default_factory=list)
    fault_free_global_cost: float | None = None  # same dataset and seed, no faults, in-process

    def to_json(self) -> dict:
        return {
            "run": self.run, "completed": self.completed, "global_cost": self.global_cost,
            "local_cost": self.local_cost, "unfairness": self.unfairness,
            "selected": self.selected, "final": {str(k): v for k, v in sorted(self.final.items())},
            "survivors": self.survivors, "messages": self.messages, "bytes": self.bytes,
            "messages_by_phase": self.messages_by_phase,
            "messages_by_iteration": {str(k): v for k, v in sorted(self.messages_by_iteration.items())},
            "per_agent": {str(k): v for k, v in sorted(self.per_agent.items())},
            "wire_bytes": self.wire_bytes, "wall_s": self.wall_s,
            "iteration_latency_s": _diffs(self.iteration_t),
            "iterations_redone": self.iterations_redone, "rejected": self.rejected,
            "faults": [f.to_json() for f in self.faults],
            "fault_free_global_cost": self.fault_free_global_cost,
            "cost_vs_fault_free": (self.global_cost[-1] - self.fault_free_global_cost
                                   if self.global_cost and self.fault_free_global_cost is not None else None),
        }


def _diffs(ts: list[float]) -> list[float]:
    return [b - a for a, b in zip(ts, ts[1:])]




def render_text(reports, spec, out: TextIO) -> None:
    print(f"swarm {spec.swarm}: {len(spec.agents)} agents, mode {spec.mode}, "
          f"{spec.epos.iterations} iterations, global cost {spec.epos.global_cost}", file=out)
    for r in reports:
        status = "completed" if r.completed else "INCOMPLETE"
        print(f"\nrun {r.run}: {status} with {len(r.survivors)} agents in {r.wall_s:.3f} s", file=out)
        if r.global_cost:
            print(f"  global cost: first {r.global_cost[0]:.6g}  last {r.global_cost[-1]:.6g}  "
                  f"({len(r.global_cost)} iterations, {r.iterations_redone} redone)", file=out)
        its = max(1, len(r.global_cost))
        print(f"  messages: {r.messages} ({r.messages / its:.1f} per iteration), "
              f"application bytes: {r.bytes} ({r.bytes / its:.0f} per iteration)", file=out)
        for phase, (n, b) in sorted(r.messages_by_phase.items()):
            print(f"    {phase:6s} {n:8d} messages {b:10d} bytes", file=out)
        if r.wire_bytes:
            print(f"  wire bytes ({r.wire_bytes['source']}): {r.wire_bytes['total']} "
                  f"(to agents {r.wire_bytes['router_to_agents']}, from agents {r.wire_bytes['agents_to_router']})",
                  file=out)
        if r.fault_free_global_cost is not None and r.global_cost:
            print(f"  fault-free run, same seed: final global cost {r.fault_free_global_cost:.6g} "
                  f"(this run {r.global_cost[-1] - r.fault_free_global_cost:+.6g})", file=out)
        if r.rejected:
            print(f"  rejected/counted: {dict(sorted(r.rejected.items()))}", file=out)
        for f in r.faults:
            j = f.to_json()
            state = "skipped: " + j["skipped"] if j["skipped"] else "applied" if j["applied"] else "not reached"
            print(f"  fault #{j['plan_index'] + 1} {j['action']} {j['agents']}: {state}; detect "
                  f"{_s(j['detect_s'])}, view agreed {_s(j['resume_s'])}, first repaired iteration {_s(j['repair_s'])}",
                  file=out)


def _s(v) -> str:
    return "-" if v is None else f"{v:.3f} s"
