"""Plan selectors by name, so worker processes can build their own (selectors need not pickle).

'epos' is the real one (`dorl_runtime.epos.selector.EposSelector`); 'sequential-greedy' and
'random' are the cheap selectors of `dorl_runtime.env.selection`, for tests and quick runs.
'auto' is EPOS.
"""

from __future__ import annotations

from dataclasses import dataclass

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.env.selection import PlanSelector, RandomSelector, SequentialGreedySelector
from dorl_runtime.methods.catalog import SELECTOR_NAMES


class SelectorUnavailable(ValueError):
    """No plan selector has that name."""


def resolve_selector(name: str) -> str:
    """The concrete selector name that `name` stands for ('auto' is 'epos')."""
    if name not in SELECTOR_NAMES:
        raise SelectorUnavailable(f"unknown plan selector {name!r}; choose one of {', '.join(SELECTOR_NAMES)}")
    return "epos" if name == "auto" else name


def make_selector(name: str, cfg: ScenarioConfig | None = None) -> PlanSelector:
    """The named selector; EPOS takes its iterations and early stop from `cfg.epos`."""
    name = resolve_selector(name)
    if name == "epos":
        # epos: ~0.1 s of import (its engines and wire format), paid when a selector is built, not by
        # `dorl --help`, which reads the method registry and so this module
        from dorl_runtime.epos.selector import EposSelector

        # bytes are measured for the communication-cost study, not needed to select; skipping the
        # encoding makes a selection several times cheaper
        return EposSelector.from_config((cfg or ScenarioConfig()).epos, measure_bytes=False)
    if name == "sequential-greedy":
        return SequentialGreedySelector()
    return RandomSelector()


@dataclass(frozen=True)
class NamedSelector:
    """A selector by its concrete name, built where a world runs: the `SelectorFactory` that
    `env.vecenv.WorldVecEnv` takes (it pickles into worker processes; a selector need not)."""

    name: str

    @classmethod
    def of(cls, name: str) -> "NamedSelector":
        return cls(resolve_selector(name))

    def __call__(self, cfg: ScenarioConfig) -> PlanSelector:
        return make_selector(self.name, cfg)
