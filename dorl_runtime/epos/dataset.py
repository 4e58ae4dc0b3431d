"""The I-EPOS dataset folder format: `agent_<i>.plans` files and one `*.target` file.

A plans file has one plan per line, `cost:v0,v1,...` (the cost is the plan's score: its
discomfort or energy); a target file has the goal as one comma-separated line. Agent ids are the
`<i>` of the file names; plan indices are line positions (blank lines are skipped, not counted).
Every problem is refused with the file and, where there is one, the line.

This module is the format's only home: whoever lists a folder's agents, finds one agent's file
or writes a dataset (`write_dataset`) goes through it.
"""

from __future__ import annotations

import math
import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dorl_runtime.epos.plans import PlanSet
from dorl_runtime.epos.problem import EposProblem

_AGENT_FILE = re.compile(r"^agent_(\d+)\.plans$")
_HEX_OR_SPECIAL = re.compile(r"[xXnN_]")  # spellings the C parser and float() read differently


class DatasetError(ValueError):
    """A dataset that cannot be read as I-EPOS plans and target."""


@dataclass(frozen=True, slots=True)
class EposDataset:
    path: Path
    ids: tuple[int, ...]
    values: tuple[np.ndarray, ...]  # per agent (L, dim)
    costs: tuple[np.ndarray, ...]  # per agent (L,)
    target: np.ndarray | None
    target_path: Path | None

    @property
    def dim(self) -> int:
        return int(self.values[0].shape[1])

    def problem(self, *, sparse: bool = False) -> EposProblem:
        """The agents' plans as an EPOS problem.

        Dense by default: costs are then computed in the reference's arithmetic, so exact ties —
        and with them the seeded tie-breaks — fall as in I-EPOS. `sparse=True` stores plans that
        are integer-valued and mostly zero sparsely (faster; ties can differ in the last bit).
        """
        make = PlanSet.from_dense_auto if sparse else PlanSet.from_dense
        plans = tuple(make(v, c) for v, c in zip(self.values, self.costs))
        return EposProblem(plans=plans, goal=self.target, ids=self.ids)


def agent_files(folder: str | Path) -> list[tuple[int, Path]]:
    """(agent id, plans file) of every `agent_<i>.plans` in the folder, by id; other names are not agents."""
    found = ((int(m.group(1)), p) for p in Path(folder).iterdir() if (m := _AGENT_FILE.match(p.name)))
    return sorted(found, key=lambda t: t[0])


def agent_ids(folder: str | Path) -> tuple[int, ...]:
    return tuple(aid for aid, _ in agent_files(folder))


def plans_path(folder: str | Path, agent: int) -> Path:
    return Path(folder) / f"agent_{agent}.plans"


def write_dataset(folder: str | Path, plans: Mapping[int, tuple[np.ndarray, np.ndarray]],
                  goal: np.ndarray | None = None, target_name: str = "goal.target") -> Path:
    """Write {agent id: (values (L, dim), costs (L,))} and the goal as a dataset `read_dataset` reads back.

    Integral values are written as integers (drone plans are counts), others as Python floats,
    so the numbers read back are the numbers written.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for aid, (values, costs) in plans.items():
        lines = [f"{float(c)!r}:{_format_numbers(row)}" for c, row in zip(costs, np.asarray(values))]
        plans_path(folder, aid).write_text("\n".join(lines) + "\n", encoding="utf-8")
    if goal is not None:
        (folder / target_name).write_text(_format_numbers(np.asarray(goal)) + "\n", encoding="utf-8")
    return folder


def _format_numbers(row: np.ndarray) -> str:
    if np.all(row == np.round(row)):
        return ",".join(str(int(x)) for x in row)
    return ",".join(repr(float(x)) for x in row)


def _parse_numbers(text: str, where: str, what: str) -> np.ndarray:
    # fast path: numpy's C parser, trusted only when it consumed exactly one value per field
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            values = np.fromstring(text, dtype=np.float64, sep=",")
        except ValueError:
            values = None
    if values is not None and values.size == text.count(",") + 1 and np.all(np.isfinite(values)) \
            and not _HEX_OR_SPECIAL.search(text):
        return values
    parts = [p.strip() for p in text.split(",")]
    if any(p == "" for p in parts):
        raise DatasetError(f"{where}: empty value in the {what}")
    try:
        values = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError:
        bad = next(p for p in parts if not _is_number(p))
        raise DatasetError(f"{where}: {bad!r} in the {what} is not a number") from None
    if not np.all(np.isfinite(values)):
        raise DatasetError(f"{where}: the {what} has a non-finite value")
    return values


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def read_plans(path: Path, max_plans: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(values (L, dim), costs (L,)) of one plans file."""
    try:
        return _read_plans(path, max_plans)
    except UnicodeDecodeError as err:
        raise DatasetError(_not_text(path, err)) from None


def _not_text(path: Path, err: UnicodeDecodeError) -> str:
    """`FILE:LINE: not UTF-8 text`: the line of the first byte that is not UTF-8 (the file is
    read again, as bytes, only on this error path)."""
    where, byte = str(path), err.object[err.start]
    try:
        data = path.read_bytes()
        data.decode("utf-8")
    except UnicodeDecodeError as first:
        line = data.count(b"\n", 0, first.start) + 1
        where, byte = f"{path}:{line}", data[first.start]
    except OSError:
        pass
    return f"{where}: not UTF-8 text (byte 0x{byte:02x})"


def _read_plans(path: Path, max_plans: int | None) -> tuple[np.ndarray, np.ndarray]:
    rows: list[np.ndarray] = []
    costs: list[float] = []
    with open(path, encoding="utf-8-sig") as fh:  # tolerate a byte-order mark
        for lineno, line in enumerate(fh, start=1):
            if max_plans is not None and len(rows) >= max_plans:
                break
            line = line.strip()
            if not line:
                continue
            where = f"{path}:{lineno}"
            cost_text, sep, vec_text = line.partition(":")
            if not sep:
                raise DatasetError(f"{where}: expected 'cost:v0,v1,...', found no ':'")
            try:
                cost = float(cost_text.strip())
            except ValueError:
                raise DatasetError(f"{where}: plan cost {cost_text.strip()!r} is not a number") from None
            if math.isinf(cost):
                raise DatasetError(f"{where}: plan cost is infinite")
            values = _parse_numbers(vec_text, where, "plan")
            if rows and values.size != rows[0].size:
                raise DatasetError(f"{where}: plan has {values.size} values, the first plan of this file has {rows[0].size}")
            rows.append(values)
            costs.append(cost)
    if not rows:
        raise DatasetError(f"{path}: no plans")
    return np.vstack(rows), np.array(costs)


def read_target(path: Path) -> np.ndarray:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as err:
        raise DatasetError(_not_text(path, err)) from None
    lines = [(n, l.strip()) for n, l in enumerate(text.splitlines(), 1) if l.strip()]
    if not lines:
        raise DatasetError(f"{path}: the target file is empty")
    if len(lines) > 1:
        raise DatasetError(f"{path}:{lines[1][0]}: the target must be one comma-separated line")
    return _parse_numbers(lines[0][1], f"{path}:{lines[0][0]}", "target")


def find_target(folder: Path) -> Path | None:
    targets = sorted(folder.glob("*.target"))
    if len(targets) > 1:
        names = ", ".join(t.name for t in targets)
        raise DatasetError(f"{folder}: several target files ({names}); choose one with --target")
    return targets[0] if targets else None


def read_dataset(folder: str | Path, *, max_plans: int | None = None, target: str | Path | None = None,
                 need_target: bool = True) -> EposDataset:
    folder = Path(folder)
    if not folder.is_dir():
        raise DatasetError(f"{folder}: not a folder")
    if max_plans is not None and max_plans < 1:
        raise DatasetError(f"the plan limit must be >= 1, got {max_plans}")
    files = agent_files(folder)
    if not files:
        raise DatasetError(f"{folder}: no agent_<i>.plans files")
    ids, values, costs = [], [], []
    for aid, path in files:
        v, c = read_plans(path, max_plans)
        if values and v.shape[1] != values[0].shape[1]:
            raise DatasetError(f"{path}: plans have {v.shape[1]} values, {files[0][1].name} has {values[0].shape[1]}")
        ids.append(aid)
        values.append(v)
        costs.append(c)
    dim = values[0].shape[1]
    # a cost without a goal (var) reads no target unless one is named
    target_path = Path(target) if target is not None else find_target(folder) if need_target else None
    goal = None
    if target_path is not None:
        if not target_path.is_file():
            raise DatasetError(f"{target_path}: no such target file")
        goal = read_target(target_path)
        if goal.size != dim:
            raise DatasetError(f"{target_path}: the target has {goal.size} values, plans have {dim}")
    elif need_target:
        raise DatasetError(f"{folder}: no *.target file (the chosen global cost needs a goal)")
    return EposDataset(folder, tuple(ids), tuple(values), tuple(costs), goal, target_path)
