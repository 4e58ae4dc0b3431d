"""Readable output of `dorl swarm up` (the `--json` form is `RunReport.to_json`)."""

from __future__ import annotations

from typing import TextIO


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
