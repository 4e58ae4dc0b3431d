"""What a swarm is asked to be (`SwarmSpec`), and the error when it cannot come up."""

from __future__ import annotations

import math
import secrets
from dataclasses import dataclass, field

from dorl_runtime.agent.zconf import Credentials
from dorl_runtime.epos.problem import EposConfig
from dorl_runtime.swarm.faults import FaultPlan


class SwarmError(RuntimeError):
    """The swarm could not be brought up (router or agents did not start in time)."""


@dataclass
class SwarmSpec:
    dataset: str | None  # None: the agents are flying drones (`agent_args` say how)
    agents: list[int]
    epos: EposConfig
    max_plans: int | None = None
    target: str | None = None  # the goal file, when the dataset folder has several
    faults: FaultPlan | None = None
    netns: bool = False
    mode: str = "tree"  # or "all-to-all"
    lease_ms: int = 1000
    epos_timeout_s: float = 1.0
    ready_timeout_s: float = 60.0
    run_timeout_s: float = 120.0
    log_dir: str | None = None
    swarm: str = field(default_factory=lambda: f"s{secrets.token_hex(4)}")
    # Set both to drive a swarm that already runs elsewhere (`dorl swarm run`): no processes
    # are started, faults and wire-byte counters are not available.
    connect: str | None = None
    credentials: Credentials | None = None
    warm_repair: bool = True  # survivors keep their selections across a repair (else re-select)
    agent_args: list[str] = field(default_factory=list)  # added to every agent's command line

    def __post_init__(self) -> None:
        # the CLI refuses these first, naming the option; here for whoever builds a spec in Python
        if self.mode not in ("tree", "all-to-all"):
            raise ValueError(f"mode {self.mode!r}: choose tree or all-to-all")
        if self.lease_ms < 100:
            raise ValueError(f"lease_ms={self.lease_ms} is too short (>= 100 ms)")
        for name in ("ready_timeout_s", "run_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}={value} must be a positive number of seconds")
        if self.max_plans is not None and self.max_plans < 1:
            raise ValueError(f"max_plans={self.max_plans} must be >= 1")

    @property
    def local(self) -> bool:
        """Whether this machine starts the router and the agents (not `connect`ed elsewhere)."""
        return self.connect is None

    @property
    def needs_netns(self) -> bool:
        return self.netns or (self.faults is not None and self.faults.needs_netns)
