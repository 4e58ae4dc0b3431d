"""The one scenario configuration: every knob of the world model in one documented pydantic model.

A configuration is loaded from a TOML or YAML file (`load_config`) and then overridden from the
command line with dotted `key=value` pairs (`apply_overrides`). A bad value is refused with a
`ConfigError` that names the field, the value given and what is allowed.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, computed_field, model_validator


class ConfigError(ValueError):
    """A configuration value or file is wrong; the message names where and what is allowed."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


class GridConfig(_Section):
    """The sensed map: rows × cols square cells, row 0 to the north."""

    rows: int = Field(8, ge=1, le=64, description="Number of cell rows (north to south).")
    cols: int = Field(8, ge=1, le=64, description="Number of cell columns (west to east).")
    cell_m: float = Field(200.0, gt=0, le=5000, description="Side of one square cell in metres.")

    @computed_field(description="Number of cells N = rows·cols.")  # type: ignore[prop-decorator]
    @property
    def cells(self) -> int:
        return self.rows * self.cols


class EnergyConfig(_Section):
    """The Appendix power model with the §6.1 drone (DJI Phantom 4 Pro)."""

    body_kg: float = Field(1.07, gt=0, description="Drone body mass m_b in kg.")
    battery_kg: float = Field(0.31, gt=0, description="Battery mass m_c in kg.")
    rotors: int = Field(4, ge=1, le=16, description="Number of rotors r.")
    rotor_diameter_m: float = Field(0.35, gt=0, description="Rotor diameter d in metres.")
    speed_mps: float = Field(6.94, gt=0, le=40, description="Ground speed v while flying, m/s.")
    drag_n: float = Field(4.1134, ge=0, description="Drag force F_d in forward flight, newtons.")
    air_density: float = Field(1.225, gt=0, description="Air density rho in kg/m³.")
    gravity: float = Field(9.81, gt=0, description="Gravitational acceleration g in m/s².")
    efficiency: float = Field(0.7, gt=0, le=1, description="Overall power efficiency epsilon.")
    battery_j: float = Field(159_840.0, gt=0, description="Battery capacity B in joules (6 Ah × 7.4 V).")


class PlanConfig(_Section):
    """Plan generation (§5.2, SPEC §2)."""

    per_group: int = Field(64, ge=1, le=4096, description="Plans L generated per direction group.")
    visited_cells: int = Field(2, ge=1, le=6, description="Cells |J| a plan visits.")
    reserve: float = Field(
        0.25, ge=0, lt=1, description="Battery fraction a plan must leave unused (never spent)."
    )
    budget_floor: float = Field(
        0.60, ge=0, lt=1,
        description="Least battery fraction a plan's energy budget is drawn from (uniformly up to "
        "1 − reserve), and what Greedy spends. 0.60 leaves the planners about 30 % of the battery, "
        "the paper's band, with energies within a few per cent across methods (issue 10; "
        "docs/world-model.md, calibration). 0: the original rule (budgets from the cheapest trip, "
        "Greedy hovering to the reserve), kept for the ablation.",
    )

    @model_validator(mode="after")
    def _floor_below_cap(self) -> "PlanConfig":
        if self.budget_floor > 1.0 - self.reserve:
            raise ValueError(f"plans.budget_floor={self.budget_floor} is above 1 − plans.reserve = "
                             f"{1.0 - self.reserve:g}: no budget could be drawn")
        return self


class RewardConfig(_Section):
    """The objective alpha1·Eff + alpha2·Acc − alpha3·E (Eq. 7): its weights, what sensing
    collects, and how a drone's reward credits it."""

    alpha1: float = Field(1.0, ge=0, description="Weight of mission efficiency.")
    alpha2: float = Field(1.0, ge=0, description="Weight of sensing accuracy.")
    alpha3: float = Field(1.0, ge=0, description="Weight of energy cost.")
    over_sensing: Literal["once", "count"] = Field(
        "once",
        description="What a cell-minute sensed by k drones collects (Eq. 2, env/metrics): 'once' "
        "(default) = its vehicles once, v = min(p, 1)·V, since the drones 'collect the same data' "
        "(the paper's appendix, mobility range), so Eff ≤ 1; 'count' = v = p·V literally, k times, "
        "which pays drones for piling onto one cell (kept for the ablation; docs/world-model.md).",
    )
    credit: Literal["shared", "difference"] = Field(
        "difference",
        description="How a drone's reward credits it (env/metrics.drone_rewards): 'shared' = the "
        "paper's literal r_u = Eff + Acc − E_u (kept for the ablation); 'difference' (default) = "
        "U·(what the team's Eff + Acc gain from the drone's own plan) − E_u, so a drone is paid for "
        "its own sensing, not 1/U of everyone's (docs/learning.md).",
    )


class EposSection(_Section):
    """EPOS plan selection in the world model (§5.3, SPEC §3)."""

    iterations: int = Field(40, ge=1, le=10_000, description="I-EPOS iterations per selection (SPEC §3: 40).")
    converge_after: int = Field(
        2, ge=0, le=10_000,
        description="Stop early once the global cost has not changed for this many iterations "
        "(0: always run every iteration). On the drones' plans the cost settles after ~5 "
        "iterations and the final cost is within 0.03 % of the 40-iteration one, at 1/8 of the work "
        "(docs/epos.md).",
    )


class ScenarioConfig(_Section):
    """A DO-RL scenario: map, stations, swarm, horizon, energy, plans, reward and seeds."""

    grid: GridConfig = Field(default_factory=GridConfig, description="The cell grid.")
    stations: int = Field(
        4, ge=1, le=64, description="Charging stations M; must be a square k² (k×k partition)."
    )
    drones: int = Field(16, ge=1, le=4096, description="Drones U in the swarm.")
    periods: int = Field(8, ge=1, le=10_000, description="Periods T per episode (one charge each).")
    timeslots: int = Field(30, ge=1, le=240, description="One-minute timeslots S per period.")
    energy: EnergyConfig = Field(default_factory=EnergyConfig, description="Drone power model.")
    plans: PlanConfig = Field(default_factory=PlanConfig, description="Plan generation.")
    reward: RewardConfig = Field(default_factory=RewardConfig, description="Objective weights.")
    epos: EposSection = Field(default_factory=EposSection, description="EPOS plan selection.")
    testbed: str = Field(
        "dense",
        min_length=1,
        description="Required sensing values: 'dense', 'sparse' (shipped) or a path to an .npz.",
    )
    train_fraction: float = Field(
        0.8, gt=0, lt=1, description="Leading fraction of testbed periods used for training."
    )
    split: Literal["train", "eval"] = Field(
        "eval", description="Which split episodes draw their periods from."
    )
    seed: int = Field(0, ge=0, description="Seed of every random choice in the world model.")

    @model_validator(mode="after")
    def _stations_square(self) -> "ScenarioConfig":
        k = math.isqrt(self.stations)
        if k * k != self.stations:
            raise ValueError(
                f"stations={self.stations} is not allowed: it must be a perfect square "
                "(1, 4, 9, 16, ...) so that stations sit on a k×k partition of the map"
            )
        if k > min(self.grid.rows, self.grid.cols):
            raise ValueError(
                f"stations={self.stations} needs a {k}×{k} partition but the grid is only "
                f"{self.grid.rows}×{self.grid.cols} cells"
            )
        return self


def _format_validation(err: ValidationError, source: str) -> str:
    lines = [f"invalid configuration ({source}):"]
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "<root>"
        given = e.get("input")
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = "unknown field (check the spelling; `dorl config show` lists every field)"
        lines.append(f"  {loc} = {given!r}: {msg}")
    return "\n".join(lines)


def build_config(data: dict[str, Any], source: str = "<dict>") -> ScenarioConfig:
    try:
        return ScenarioConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_validation(err, source)) from None


def load_config(path: str | Path | None) -> ScenarioConfig:
    """Read a TOML (`.toml`) or YAML (`.yaml`/`.yml`) file; None gives the defaults."""
    if path is None:
        return ScenarioConfig()
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"cannot read configuration file {p}: {err.strerror}") from None
    try:
        if p.suffix == ".toml":
            data = tomllib.loads(text)
        elif p.suffix in (".yaml", ".yml"):
            data = yaml.safe_load(text) or {}
        else:
            raise ConfigError(f"{p}: unknown configuration format {p.suffix!r}; use .toml or .yaml")
    except (tomllib.TOMLDecodeError, yaml.YAMLError) as err:
        raise ConfigError(f"{p}: not valid {p.suffix[1:].upper()}: {err}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: the top level must be a table of fields, got {type(data).__name__}")
    return build_config(data, str(p))


def _parse_scalar(text: str) -> Any:
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def apply_overrides(config: ScenarioConfig, overrides: list[str]) -> ScenarioConfig:
    """Apply `a.b=value` overrides (values parsed as YAML scalars) and re-validate."""
    data = config.model_dump(exclude_computed_fields=True)
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"override {item!r} is not of the form field.path=value")
        node = data
        parts = key.strip().split(".")
        for part in parts[:-1]:
            child = node.get(part)
            if not isinstance(child, dict):
                raise ConfigError(f"override {item!r}: {part!r} is not a section of the configuration")
            node = child
        if parts[-1] not in node:
            raise ConfigError(
                f"override {item!r}: unknown field {key!r} (`dorl config show` lists every field)"
            )
        node[parts[-1]] = _parse_scalar(raw.strip())
    return build_config(data, "command line")


def describe_fields(model: type[BaseModel] = ScenarioConfig, prefix: str = "") -> list[tuple[str, str, str]]:
    """(dotted name, default, description) of every field, for `dorl config show`."""
    rows: list[tuple[str, str, str]] = []
    for name, field in model.model_fields.items():
        ann = field.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            rows.extend(describe_fields(ann, f"{prefix}{name}."))
        else:
            default = field.get_default(call_default_factory=True)
            rows.append((f"{prefix}{name}", repr(default), field.description or ""))
    return rows
