"""What an EPOS agent core receives (events, messages) and returns (effects).

Messages carry the run id, the membership epoch and the iteration, so a driver that resends or
reorders, or survives a view change, can fence stale ones; only sums travel (privacy, SPEC §4).
Vectors are float64 arrays that receivers only read; the wire format (`wire.py`) sends them compactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np


# --- messages between agents -------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class Up:
    """Child → parent, bottom-up: the subtree's summed plans and local-cost sums."""

    run: int
    epoch: int
    iteration: int
    sender: int
    subtree_size: int  # agents in the sender's subtree (used in the first iteration of a view)
    response: np.ndarray
    dsum: float  # Σ local cost over the subtree
    dsq: float  # Σ local cost² over the subtree


@dataclass(frozen=True, slots=True, eq=False)
class Down:
    """Parent → child, top-down: the global response and whether the child's subtree is kept."""

    run: int
    epoch: int
    iteration: int
    sender: int
    agents: int  # agents in the tree
    approved: bool  # False: the subtree reverts to last iteration's selections
    final: bool  # the run stops after this iteration
    response: np.ndarray  # the global response
    dsum: float
    dsq: float


Message = Up | Down


def messages_equal(a: Message, b: Message) -> bool:
    if type(a) is not type(b):
        return False
    for name in a.__slots__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            if x.shape != y.shape or not np.array_equal(x, y):
                return False
        elif x != y:
            return False
    return True


# --- events into a core --------------------------------------------------------------------------


class Phase(Enum):
    IDLE = "idle"  # not started
    WAIT_UP = "wait-up"  # waiting for the children's responses
    WAIT_DOWN = "wait-down"  # sent up, waiting for the parent
    DONE = "done"  # run finished
    LEFT = "left"  # not a member of the current view


@dataclass(frozen=True, slots=True)
class TimerKey:
    epoch: int
    iteration: int
    phase: Phase
    # Hashed once: a driver files every timer under its key, and Enum's __hash__ is Python code.
    _hash: int = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_hash", hash((self.epoch, self.iteration, self.phase)))

    def __hash__(self) -> int:
        return self._hash


@dataclass(frozen=True, slots=True)
class Start:
    now: float = 0.0


@dataclass(frozen=True, slots=True)
class Deliver:
    message: Message
    now: float = 0.0


@dataclass(frozen=True, slots=True)
class TimerFired:
    key: TimerKey
    now: float = 0.0


@dataclass(frozen=True, slots=True)
class MembershipChanged:
    """A new view: the tree is recomputed from `members` and the run resumes at `iteration`.

    Cold (default, as I-EPOS after a reorganisation): the first iteration of the view has no
    global knowledge, like iteration 0, and every agent selects afresh. Warm: agents keep their
    selections; the first iteration of the view re-aggregates them over the new tree (no agent
    re-selects), so the run goes on from the survivors' current global response.
    """

    epoch: int
    members: tuple[int, ...]
    iteration: int
    now: float = 0.0
    warm: bool = False


Event = Start | Deliver | TimerFired | MembershipChanged


# --- effects out of a core -----------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Send:
    to: int
    message: Message


@dataclass(frozen=True, slots=True)
class SetTimer:
    key: TimerKey
    delay: float


@dataclass(frozen=True, slots=True)
class CancelTimer:
    key: TimerKey


@dataclass(frozen=True, slots=True)
class PlanSelected:
    """The agent's plan after the top-down phase of `iteration` (what it would execute)."""

    agent: int
    iteration: int
    plan: int


@dataclass(frozen=True, slots=True, eq=False)
class GlobalResponse:
    """Emitted by the root once per iteration: the global response and the local-cost sums."""

    iteration: int
    response: np.ndarray
    dsum: float
    dsq: float
    agents: int


@dataclass(frozen=True, slots=True)
class Finished:
    agent: int
    plan: int
    iterations: int


@dataclass(frozen=True, slots=True)
class Stalled:
    """A wait timed out: the driver may resend (the core already did) or change the view."""

    agent: int
    key: TimerKey
    missing: tuple[int, ...]
    now: float


@dataclass(frozen=True, slots=True)
class Rejected:
    """A peer's message that does not fit this agent's view (wrong run, epoch or sender)."""

    agent: int
    message: Message
    reason: str


Effect = Send | SetTimer | CancelTimer | PlanSelected | GlobalResponse | Finished | Stalled | Rejected
