"""What the router's role enforcement (`dorl router --roles`, agent/roles.py) costs: the same
ping-pong between two agents' sessions through a router with and without access control, side
by side in one run.

    python benchmarks/bench_acl.py              # 16 agents in the dictionary, 3000 round trips each way
    python benchmarks/bench_acl.py --agents 64 --rounds 5000

Agent 0 puts on agent 1's EPOS key (`epos/1/up/0`), agent 1 answers on agent 0's
(`epos/0/down/1`): the puts a tree run makes. Printed per router: round trips per second, the
median and 99th percentile round trip, and the router's CPU seconds per 1 000 messages
(/proc/PID/stat). Both routers get the same dictionary; only `--roles` differs. Runs alternate
(open, roles, open, roles, …) so the machine's load falls on both alike; the load average is
printed with the figures.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import tempfile
import threading
import time
from pathlib import Path

from dorl_runtime.agent import roles
from dorl_runtime.agent.zconf import Credentials, ZenohOptions, open_session
from dorl_runtime.swarm.children import Children, dorl_command
from dorl_runtime.swarm.processes import free_port

SWARM = "bench"


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def one_run(dictionary: Path, secret: Credentials, enforce: bool, rounds: int) -> dict:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    argv = dorl_command("router", "--listen", endpoint, "--auth-file", str(dictionary),
                        *(["--roles", SWARM] if enforce else []))
    env = {k: v for k, v in os.environ.items() if not k.startswith("DORL_ZENOH_")}
    with Children() as kids:
        router = kids.spawn("router", argv, env=env, stdout=subprocess.PIPE)
        if not router.proc.stdout.readline().startswith(b"dorl-router ready"):
            raise SystemExit("router did not start")

        def session(user: str):
            creds = roles.role_credentials(secret, SWARM, user)
            return open_session(ZenohOptions(mode="client", connect=(endpoint,), credentials=creds))

        with session("agent-0") as a, session("agent-1") as b:
            back = threading.Event()
            times: list[float] = []
            b.declare_subscriber(f"dorl/{SWARM}/epos/1/*/*",
                                 lambda s: b.put(f"dorl/{SWARM}/epos/0/down/1", bytes(s.payload.to_bytes())))
            a.declare_subscriber(f"dorl/{SWARM}/epos/0/*/*", lambda s: back.set())
            payload = b"x" * 200
            for _ in range(50):  # warm-up: routes declared, first batches out
                back.clear()
                a.put(f"dorl/{SWARM}/epos/1/up/0", payload)
                if not back.wait(5):
                    raise SystemExit("no answer: the router refused the agents' puts")
            cpu0, t0 = _cpu_s(router.pid), time.perf_counter()
            for _ in range(rounds):
                back.clear()
                s = time.perf_counter()
                a.put(f"dorl/{SWARM}/epos/1/up/0", payload)
                if not back.wait(5):
                    raise SystemExit("an answer was lost")
                times.append(time.perf_counter() - s)
            wall, cpu = time.perf_counter() - t0, _cpu_s(router.pid) - cpu0
    times.sort()
    return {"roundtrips_per_s": rounds / wall, "median_us": statistics.median(times) * 1e6,
            "p99_us": times[int(0.99 * len(times))] * 1e6, "router_cpu_ms_per_1000_msgs": cpu * 1e3 / (2 * rounds) * 1000}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", type=int, default=16, help="agents in the router's dictionary (and ACL)")
    ap.add_argument("--rounds", type=int, default=3000)
    ap.add_argument("--repeat", type=int, default=3, help="runs of each router, alternated")
    args = ap.parse_args()
    secret = Credentials("operator", "bench-secret-0123456789")
    with tempfile.TemporaryDirectory() as tmp:
        dictionary = Path(tmp) / "users.txt"
        roles.write_dictionary(dictionary, secret, SWARM, roles.swarm_users(range(args.agents)))
        results: dict[bool, list[dict]] = {False: [], True: []}
        for _ in range(args.repeat):
            for enforce in (False, True):
                results[enforce].append(one_run(dictionary, secret, enforce, args.rounds))
    print(f"load average {os.getloadavg()[0]:.1f}; {args.agents} agents in the dictionary, "
          f"{args.rounds} round trips a run, {args.repeat} runs each")
    for enforce, label in ((False, "no access control"), (True, "--roles")):
        rows = results[enforce]
        med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
        print(f"{label:>18}: {med['roundtrips_per_s']:8.0f} round trips/s, median {med['median_us']:6.0f} µs, "
              f"p99 {med['p99_us']:6.0f} µs, router CPU {med['router_cpu_ms_per_1000_msgs']:.1f} ms per 1000 messages")
    base = statistics.median(r["median_us"] for r in results[False])
    roled = statistics.median(r["median_us"] for r in results[True])
    print(f"median round trip with --roles ÷ without: {roled / base:.2f}")


if __name__ == "__main__":
    main()
