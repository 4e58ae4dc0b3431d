"""The EPOS tree: a complete k-ary heap over the members, computed alike by every agent.

Position 0 is the root and position p has children k·p+1 … k·p+k. Members take positions in
descending id order — the layout I-EPOS's tree server builds (peers sorted by rank, high to low,
rank = agent index) — so a run over an I-EPOS dataset uses the reference's very tree. Any agent
computes the whole tree from the membership set alone, so a membership change needs no
coordinator: every survivor recomputes the same tree for the new view.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class TreeView:
    """One agent's place in the tree."""

    agent: int
    position: int
    parent: int | None
    children: tuple[int, ...]

    @property
    def is_root(self) -> bool:
        return self.parent is None

    @property
    def is_leaf(self) -> bool:
        return not self.children


def order_members(members: Iterable[int]) -> tuple[int, ...]:
    """Heap order of the members: highest id first, as in the reference."""
    ordered = tuple(sorted({int(m) for m in members}, reverse=True))
    if not ordered:
        raise ValueError("the membership set is empty")
    return ordered


def parent_position(position: int, children: int) -> int | None:
    return None if position == 0 else (position - 1) // children


def child_positions(position: int, size: int, children: int) -> range:
    first = children * position + 1
    return range(min(first, size), min(first + children, size))


def build_tree(members: Iterable[int], children: int = 2) -> dict[int, TreeView]:
    """Every member's view of the tree."""
    if children < 1:
        raise ValueError(f"children must be >= 1, got {children}")
    order = order_members(members)
    views = {}
    for pos, agent in enumerate(order):
        par = parent_position(pos, children)
        views[agent] = TreeView(
            agent=agent,
            position=pos,
            parent=None if par is None else order[par],
            children=tuple(order[c] for c in child_positions(pos, len(order), children)),
        )
    return views


def view_of(agent: int, members: Iterable[int], children: int = 2) -> TreeView | None:
    """`agent`'s view, or None when it is not a member; O(1) after ordering."""
    order = order_members(members)
    try:
        pos = order.index(int(agent))
    except ValueError:
        return None
    par = parent_position(pos, children)
    return TreeView(
        agent=int(agent),
        position=pos,
        parent=None if par is None else order[par],
        children=tuple(order[c] for c in child_positions(pos, len(order), children)),
    )


def depth_levels(size: int, children: int = 2) -> list[range]:
    """Positions grouped by depth, root first."""
    levels, start, width = [], 0, 1
    while start < size:
        levels.append(range(start, min(start + width, size)))
        start += width
        width *= children
    return levels


class Tree:
    """The whole tree as arrays indexed by heap position, for the vectorised fast paths.

    `children[p]` lists p's child positions, padded with `size`: the callers keep a zero row at
    index `size`, so a missing child reads as an all-zero response.
    """

    def __init__(self, size: int, k: int) -> None:
        self.size = size
        self.children = np.full((size, k), size, dtype=np.int64)
        self.n_children = np.zeros(size, dtype=np.int64)
        for p in range(size):
            cs = list(child_positions(p, size, k))
            self.children[p, : len(cs)] = cs
            self.n_children[p] = len(cs)
        self.has_child = np.arange(k)[None, :] < self.n_children[:, None]  # (size, k): slot j is a real child
        self.parent = np.array([-1] + [(p - 1) // k for p in range(1, size)], dtype=np.int64)
        self.slot = np.array([-1] + [(p - 1) % k for p in range(1, size)], dtype=np.int64)
        self.levels = [np.arange(r.start, r.stop) for r in depth_levels(size, k)]
        sub = np.ones(size, dtype=np.int64)
        for p in range(size - 1, 0, -1):
            sub[self.parent[p]] += sub[p]
        self.subtree = sub
