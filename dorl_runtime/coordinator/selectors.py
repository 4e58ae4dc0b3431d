"""Plan selectors by name, so worker processes can build their own (selectors need not pickle).

'epos' is the real one (`dorl_runtime.epos.selector.EposSelector`); 'sequential-greedy' and
'random' are the cheap selectors of `dorl_runtime.env.selection`, for tests and quick runs.
'auto' is EPOS when it is installed, else sequential-greedy (with the choice recorded).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from dorl_runtime.config import ScenarioConfig

from dorl_runtime.env.selection import (
    CandidatePlans,
    PlanSelector,
    RandomSelector,
    SelectionResult,
    SequentialGreedySelector,
)

SELECTOR_NAMES = ("auto", "epos", "sequential-greedy", "random")


class SelectorUnavailable(ValueError):
    """The named selector cannot be built here."""


def epos_available() -> bool:
    try:
        from dorl_runtime.epos.selector import EposSelector  # noqa: F401
    except ImportError:
        return False
    return True


def resolve_selector(name: str) -> str:
    """The concrete selector name 'auto' stands for here ('epos' if importable)."""
    if name not in SELECTOR_NAMES:
        raise SelectorUnavailable(f"unknown plan selector {name!r}; choose one of {', '.join(SELECTOR_NAMES)}")
    if name == "auto":
        return "epos" if epos_available() else "sequential-greedy"
    return name


def make_selector(name: str, cfg: ScenarioConfig | None = None) -> PlanSelector:
    """The named selector; EPOS takes its iterations and early stop from `cfg.epos`."""
    name = resolve_selector(name)
    if name == "epos":
        try:
            from dorl_runtime.epos.selector import EposSelector
        except ImportError as err:
            raise SelectorUnavailable(f"the EPOS selector is not available ({err})") from None
        # bytes are measured for the communication-cost study, not needed to select; skipping the
        # encoding makes a selection several times cheaper
        return EposSelector.from_config((cfg or ScenarioConfig()).epos, measure_bytes=False)
    if name == "sequential-greedy":
        return SequentialGreedySelector()
    return RandomSelector()


class TimedSelector:
    """Wraps a selector and adds up the seconds spent selecting (for the time breakdown)."""

    def __init__(self, inner: PlanSelector) -> None:
        self.inner = inner
        self.seconds = 0.0
        self.calls = 0

    def select(self, candidates: Sequence[CandidatePlans], goal: np.ndarray, *, seed: int) -> SelectionResult:
        t = time.perf_counter()
        try:
            return self.inner.select(candidates, goal, seed=seed)
        finally:
            self.seconds += time.perf_counter() - t
            self.calls += 1
