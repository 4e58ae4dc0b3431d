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
    landed_s: float | None = None  # seconds after the run command went out that it was applied
    landed_iteration: int | None = None  # the root's iteration in flight when it was applied
    in_run: bool | None = None  # applied before the run ended (False: it landed too late)
    reason: str | None = None  # why it was not applied, or why it did not count for this run

    def to_json(self) -> dict:
        return {
            "action": self.fault.action, "agents": self.targets, "plan_index": self.fault.index,
            "at_s": self.fault.at_s, "at_iteration": self.fault.at_iteration,
            "applied": self.applied_t is not None, "skipped": self.skipped, "method": self.method,
            "landed_s": self.landed_s, "landed_iteration": self.landed_iteration, "in_run": self.in_run,
            "reason": self.reason if self.reason is not None else self.skipped,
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
    # What the figures count. `members`: the agents that started the run; `missing_at_start`:
    # agents of the swarm that did not, and why. `stop_reason`: completed, lost majority, timed out.
    members: list[int] = field(default_factory=list)
    missing_at_start: dict[int, str] = field(default_factory=dict)
    stop_reason: str = ""
    iterations_reached: int = 0  # distinct iterations the root reported
    selected_by_agent: dict[int, list[int | None]] = field(default_factory=dict)  # None: not known
    messages_counted_agents: list[int] = field(default_factory=list)  # whose sends `messages` sums
    fault_free_agents: list[int] = field(default_factory=list)  # what `fault_free_global_cost` runs
    fault_free_survivors_global_cost: float | None = None  # the same, over the survivors only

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
            "cost_vs_fault_free": self.cost_vs_fault_free(),
            "cost_vs_fault_free_agents": self.survivors if self.cost_vs_fault_free() is not None else [],
            "members": self.members,
            "missing_at_start": {str(k): v for k, v in sorted(self.missing_at_start.items())},
            "stop_reason": self.stop_reason, "iterations_reached": self.iterations_reached,
            "selected_agents": sorted(self.members),
            "selected_by_agent": {str(k): v for k, v in sorted(self.selected_by_agent.items())},
            "messages_counted_agents": self.messages_counted_agents,
            "messages_uncounted_agents": sorted(set(self.members) - set(self.messages_counted_agents)),
            "fault_free_agents": self.fault_free_agents,
            "fault_free_survivors_global_cost": self.fault_free_survivors_global_cost,
        }

    def cost_vs_fault_free(self) -> float | None:
        """Final global cost minus the fault-free one over the same agents (the survivors); None
        for a run that did not complete (its last cost is not a final one) or no like reference."""
        if not self.global_cost or not self.completed:
            return None
        if self.fault_free_survivors_global_cost is not None:
            return self.global_cost[-1] - self.fault_free_survivors_global_cost
        if self.fault_free_global_cost is not None and sorted(self.fault_free_agents) == sorted(self.survivors):
            return self.global_cost[-1] - self.fault_free_global_cost
        return None


def _diffs(ts: list[float]) -> list[float]:
    return [b - a for a, b in zip(ts, ts[1:])]




def render_text(reports, spec, out: TextIO) -> None:
    print(f"swarm {spec.swarm}: {len(spec.agents)} agents, mode {spec.mode}, "
          f"{spec.epos.iterations} iterations, global cost {spec.epos.global_cost}", file=out)
    for r in reports:
        status = "completed" if r.completed else f"INCOMPLETE ({r.stop_reason})"
        print(f"\nrun {r.run}: {status} with {len(r.survivors)} of {len(r.members)} agents in {r.wall_s:.3f} s, "
              f"{r.iterations_reached} iterations reached", file=out)
        for a, why in sorted(r.missing_at_start.items()):
            print(f"  agent {a} missing at start: {why}", file=out)
        if r.global_cost:
            print(f"  global cost: first {r.global_cost[0]:.6g}  last {r.global_cost[-1]:.6g}  "
                  f"({len(r.global_cost)} iterations, {r.iterations_redone} redone)", file=out)
        its = max(1, len(r.global_cost))
        uncounted = sorted(set(r.members) - set(r.messages_counted_agents))
        print(f"  messages: {r.messages} ({r.messages / its:.1f} per iteration), "
              f"application bytes: {r.bytes} ({r.bytes / its:.0f} per iteration)"
              + (f"; sent by agents {uncounted} not counted (no final report)" if uncounted else ""), file=out)
        for phase, (n, b) in sorted(r.messages_by_phase.items()):
            print(f"    {phase:6s} {n:8d} messages {b:10d} bytes", file=out)
        if r.wire_bytes:
            print(f"  wire bytes ({r.wire_bytes['source']}): {r.wire_bytes['total']} "
                  f"(to agents {r.wire_bytes['router_to_agents']}, from agents {r.wire_bytes['agents_to_router']})",
                  file=out)
        if r.fault_free_global_cost is not None and r.global_cost:
            diff = r.cost_vs_fault_free()
            vs = f"this run {diff:+.6g} over its {len(r.survivors)} survivors" if diff is not None else "not comparable"
            print(f"  fault-free run, same seed, {len(r.fault_free_agents)} agents: final global cost "
                  f"{r.fault_free_global_cost:.6g} ({vs})", file=out)
        if r.rejected:
            print(f"  rejected/counted: {dict(sorted(r.rejected.items()))}", file=out)
        for f in r.faults:
            j = f.to_json()
            state = "skipped: " + j["skipped"] if j["skipped"] else (
                f"applied at {_s(j['landed_s'])}, iteration {j['landed_iteration']}"
                + ("" if j["in_run"] is not False else " (after the run ended)") if j["applied"]
                else "not reached: " + (j["reason"] or "-"))
            print(f"  fault #{j['plan_index'] + 1} {j['action']} {j['agents']}: {state}; detect "
                  f"{_s(j['detect_s'])}, view agreed {_s(j['resume_s'])}, first repaired iteration {_s(j['repair_s'])}",
                  file=out)


def _s(v) -> str:
    return "-" if v is None else f"{v:.3f} s"
