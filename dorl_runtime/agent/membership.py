"""Who is alive, from liveliness samples — no I/O, so every ordering of samples is unit-testable.

Each agent process declares one token `alive/<id>/<incarnation>`; a restarted process gets a new,
larger incarnation. Zenoh may deliver a DELETE twice (once when the router expires the link and
again when the session is cleaned up) and may deliver an old incarnation's DELETE after the new
incarnation's PUT, so `apply` is idempotent: a DELETE only removes the incarnation it names, and
a PUT of an older incarnation than the one known is ignored.

A run works on a `View`: the members when the run started. Agents that join during a run wait
for the next one; agents that leave shrink the view and bump its epoch, which every message
carries, so a message from before the repair is recognised and dropped.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field


def agent_sort_key(agent: str) -> tuple:
    """Numeric ids in numeric order (2 before 10), then anything else by text."""
    return (0, int(agent), agent) if agent.isdigit() else (1, 0, agent)


def digest(members) -> str:
    """A short name of a member set, equal on every agent that has the same set."""
    text = ",".join(sorted((str(m) for m in members), key=agent_sort_key))
    return hashlib.blake2s(text.encode(), digest_size=6).hexdigest()


class Membership:
    """The newest live incarnation of every agent seen in liveliness."""

    def __init__(self) -> None:
        self._alive: dict[str, int] = {}
        self.duplicate_deletes = 0

    def put(self, agent: str, incarnation: int) -> bool:
        """Returns True when the member set (or an incarnation) changed."""
        known = self._alive.get(agent)
        if known is not None and incarnation <= known:
            return False
        self._alive[agent] = incarnation
        return True

    def delete(self, agent: str, incarnation: int) -> bool:
        """Returns True only when this removed a live member; repeats and stale ones are no-ops."""
        if self._alive.get(agent) != incarnation:
            self.duplicate_deletes += 1
            return False
        del self._alive[agent]
        return True

    def __contains__(self, agent: str) -> bool:
        return agent in self._alive

    def __len__(self) -> int:
        return len(self._alive)

    def incarnation(self, agent: str) -> int | None:
        return self._alive.get(agent)

    @property
    def members(self) -> tuple[str, ...]:
        return tuple(sorted(self._alive, key=agent_sort_key))

    @property
    def digest(self) -> str:
        return digest(self._alive)


@dataclass(frozen=True, slots=True)
class View:
    """The members that take part in one run, at one epoch of that run."""

    run: int
    epoch: int
    members: tuple[str, ...]
    # a function of `members`, computed once: every EPOS message sent or received is fenced on it
    digest: str = field(init=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "digest", digest(self.members))

    def without(self, gone: set[str]) -> "View":
        """The next epoch after `gone` left (joiners never enter a running view)."""
        keep = tuple(m for m in self.members if m not in gone)
        return View(self.run, self.epoch + 1, keep)
