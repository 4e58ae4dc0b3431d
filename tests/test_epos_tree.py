"""The tree every agent computes alone from the membership set."""

import pytest

from dorl_runtime.epos.tree import build_tree, depth_levels, order_members, view_of


def test_binary_heap_with_the_highest_id_at_the_root():
    views = build_tree(range(7), children=2)
    assert order_members(range(7)) == (6, 5, 4, 3, 2, 1, 0)
    assert views[6].is_root and views[6].children == (5, 4)
    assert views[5].parent == 6 and views[5].children == (3, 2)
    assert views[4].children == (1, 0)
    assert all(views[a].is_leaf for a in (3, 2, 1, 0))


def test_k_ary_and_partial_last_level():
    views = build_tree(range(6), children=3)
    assert views[5].children == (4, 3, 2)
    assert views[4].children == (1, 0)
    assert views[3].children == () and views[3].parent == 5


def test_every_member_computes_the_same_tree():
    members = [17, 3, 99, 42, 8, 23, 5, 61]
    views = build_tree(members, 2)
    for m in members:
        assert view_of(m, reversed(members), 2) == views[m]
    parents = [v.parent for v in views.values()]
    assert parents.count(None) == 1
    assert sum(len(v.children) for v in views.values()) == len(members) - 1


def test_recomputed_when_a_member_leaves():
    before = build_tree(range(7))
    after = build_tree([m for m in range(7) if m != 5])
    assert before[6].children == (5, 4)
    assert after[6].children == (4, 3)
    assert view_of(5, [m for m in range(7) if m != 5]) is None


def test_levels_and_errors():
    assert [list(r) for r in depth_levels(10, 2)] == [[0], [1, 2], [3, 4, 5, 6], [7, 8, 9]]
    with pytest.raises(ValueError, match="empty"):
        build_tree([])
    with pytest.raises(ValueError, match="children"):
        build_tree([1, 2], children=0)
