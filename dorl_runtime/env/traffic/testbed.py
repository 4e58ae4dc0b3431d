"""A traffic testbed: the required sensing values V[t, n, s] and where they came from.

On disk a testbed is one `.npz` (numpy, no pickles) with
  values      uint16 (periods, cells, slots): distinct vehicles in cell n during minute s of period t
  entries     int32 (minutes,): distinct vehicles that entered the window during each minute
              (empty for a testbed made by hand: vehicles_per_hour is then unknown)
  grid        int64 [rows, cols]
  cell_m      float64 scalar
  provenance  a JSON string (scenario, window, seed, SUMO version, build command, ...)
  format      int scalar, the file format version

`load_testbed('dense')` / `load_testbed('sparse')` read the testbeds shipped as package data;
any other name is a path. Every problem with a file is a `TestbedError` naming the file.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

FORMAT_VERSION = 1
SLOTS = 30  # one-minute timeslots per period (one battery charge), SPEC §1
SHIPPED = ("dense", "sparse")
_REQUIRED = ("values", "entries", "grid", "cell_m", "provenance")


class TestbedError(ValueError):
    """A testbed file or a traffic scenario is unusable; the message names the file and the problem."""

    __test__ = False  # not a pytest test class despite the name


@dataclass(frozen=True)
class Testbed:
    """V[t, n, s] as read-only int64 counts, the window geometry and the provenance."""

    __test__ = False

    values: np.ndarray
    rows: int
    cols: int
    cell_m: float
    provenance: dict = field(default_factory=dict)
    # distinct vehicles entering the window in each simulated (or tiled) minute; length ≥ periods·slots
    entries: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __post_init__(self) -> None:
        v = np.asarray(self.values)
        if v.ndim != 3:
            raise ValueError(f"values must be (periods, cells, slots), got shape {v.shape}")
        if v.shape[1] != self.rows * self.cols:
            raise ValueError(f"values have {v.shape[1]} cells but the grid is {self.rows}×{self.cols}")
        if v.size and v.min() < 0:
            raise ValueError("values must be non-negative counts")
        # int64 so that the env's (v - V)**2 and sums never wrap; read-only because frozen
        v = v.astype(np.int64, copy=True)
        v.setflags(write=False)
        e = np.asarray(self.entries).astype(np.int64, copy=True)
        e.setflags(write=False)
        object.__setattr__(self, "values", v)
        object.__setattr__(self, "entries", e)

    @property
    def periods(self) -> int:
        return int(self.values.shape[0])

    @property
    def cells(self) -> int:
        return int(self.values.shape[1])

    @property
    def slots(self) -> int:
        return int(self.values.shape[2])


def _shipped_path(name: str) -> Path:
    return Path(str(resources.files("dorl_runtime.env").joinpath("data", f"{name}.npz")))


def resolve_testbed_path(name_or_path: str | os.PathLike) -> Path:
    """'dense'/'sparse' → the shipped package file; anything else is taken as a path."""
    s = os.fspath(name_or_path)
    if s in SHIPPED:
        return _shipped_path(s)
    return Path(s)


def load_testbed(name_or_path: str | os.PathLike) -> Testbed:
    path = resolve_testbed_path(name_or_path)
    label = f"{name_or_path} ({path})" if os.fspath(name_or_path) in SHIPPED else str(path)
    if not path.exists():
        hint = " (the shipped testbed is missing: reinstall, or rebuild it with `dorl traffic build`)" \
            if os.fspath(name_or_path) in SHIPPED else ""
        raise TestbedError(f"testbed {label}: no such file{hint}")
    if path.is_dir():
        raise TestbedError(f"testbed {label}: is a directory, expected an .npz file")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in _REQUIRED if k not in z.files]
            if missing:
                raise TestbedError(f"testbed {label}: not a dorl testbed, missing arrays {missing}")
            values = z["values"]
            entries = z["entries"]
            grid = z["grid"]
            cell_m = float(z["cell_m"])
            prov_text = str(z["provenance"])
    except TestbedError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as err:
        raise TestbedError(f"testbed {label}: cannot read it as .npz ({type(err).__name__}: {err})") from None
    try:
        provenance = json.loads(prov_text)
    except json.JSONDecodeError as err:
        raise TestbedError(f"testbed {label}: provenance is not valid JSON ({err})") from None
    if grid.shape != (2,) or not np.issubdtype(grid.dtype, np.integer):
        raise TestbedError(f"testbed {label}: 'grid' must be [rows, cols], got {grid.tolist()}")
    rows, cols = int(grid[0]), int(grid[1])
    if values.ndim != 3 or values.shape[1] != rows * cols or values.shape[2] != SLOTS or values.shape[0] < 1:
        raise TestbedError(
            f"testbed {label}: values have shape {list(values.shape)}, expected "
            f"[periods ≥ 1, {rows * cols} cells ({rows}×{cols}), {SLOTS} slots]"
        )
    if not np.issubdtype(values.dtype, np.integer):
        raise TestbedError(f"testbed {label}: values must be integer counts, got dtype {values.dtype}")
    if entries.ndim != 1 or not np.issubdtype(entries.dtype, np.integer):
        raise TestbedError(f"testbed {label}: 'entries' must be a 1-D integer array per minute, "
                           f"got shape {list(entries.shape)} dtype {entries.dtype}")
    if not (cell_m > 0):
        raise TestbedError(f"testbed {label}: cell size {cell_m} m is not positive")
    return Testbed(values=values, rows=rows, cols=cols, cell_m=cell_m, provenance=provenance, entries=entries)


def save_testbed(path: str | os.PathLike, testbed: Testbed) -> None:
    """Write atomically: a temp file in the same directory, fsync, then os.replace."""
    path = Path(path)
    if path.suffix != ".npz":
        raise TestbedError(f"testbed {path}: the output file must end in .npz")
    vmax = int(testbed.values.max()) if testbed.values.size else 0
    if vmax > np.iinfo(np.uint16).max:
        raise TestbedError(f"testbed {path}: a cell-minute count of {vmax} does not fit the uint16 format")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".npz.tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez_compressed(
                fh,
                values=testbed.values.astype(np.uint16),
                entries=testbed.entries.astype(np.int32),
                grid=np.array([testbed.rows, testbed.cols], dtype=np.int64),
                cell_m=np.float64(testbed.cell_m),
                provenance=np.array(json.dumps(testbed.provenance, sort_keys=True)),
                format=np.int64(FORMAT_VERSION),
            )
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; a testbed is ordinary, shareable data
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def vehicles_per_hour(tb: Testbed) -> float | None:
    """Mean distinct vehicles entering the window per hour over the horizon (None: not recorded)."""
    minutes = tb.periods * tb.slots
    if tb.entries.shape[0] < minutes:  # a testbed made by hand, not by a build
        return None
    return float(tb.entries[:minutes].sum()) * 60.0 / minutes


def testbed_info(tb: Testbed) -> dict:
    """The summary `dorl traffic info --json` prints."""
    per_cell = tb.values.sum(axis=(0, 2))
    busiest = int(per_cell.argmax())
    per_period = tb.values.sum(axis=(1, 2))
    vph = vehicles_per_hour(tb)
    return {
        "shape": [tb.periods, tb.cells, tb.slots],
        "rows": tb.rows,
        "cols": tb.cols,
        "cell_m": tb.cell_m,
        "hours": tb.periods * tb.slots / 60.0,
        "vehicles_per_hour": None if vph is None else round(vph, 1),
        "total": int(tb.values.sum()),
        "per_period": [int(x) for x in per_period],
        "busiest_cell": {
            "index": busiest,
            "row": busiest // tb.cols,
            "col": busiest % tb.cols,
            "total": int(per_cell[busiest]),
        },
        "max_cell_minute": int(tb.values.max()),
        "mean_cell_minute": round(float(tb.values.mean()), 3),
        "empty_cell_minutes": round(float((tb.values == 0).mean()), 4),
        "provenance": tb.provenance,
    }


testbed_info.__test__ = False  # type: ignore[attr-defined]  # pytest would collect it when imported in tests
