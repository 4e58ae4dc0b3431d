"""One agent's candidate plans, dense (I-EPOS datasets) or sparse (drone plans), plus per-plan sums.

Scoring a plan p on a response x = base + p needs Σp, Σp², Σw·p (constants per plan, computed once
per goal) and Σbase·p (one dot product per plan). A sparse plan stores the flat indices of its
non-zeros, padded to a common width with index `dim`, which points at a zero slot appended to
`base`; a dense plan is a row of an (L, dim) matrix.

Sparse plans must be integer-valued: then every sum above is exact, whatever its order or padding,
which is what lets the vectorised fast path batch plans of different widths and still agree with
the per-agent cores bit for bit.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from dorl_runtime.epos.costs import GlobalCost


@dataclass(frozen=True, slots=True, eq=False)
class PlanSet:
    dim: int
    costs: np.ndarray  # (L,) each plan's own cost (energy, discomfort) as given
    dense: np.ndarray | None = None  # (L, dim) float64
    idx: np.ndarray | None = None  # (L, K) int64, padded with `dim`
    val: np.ndarray | None = None  # (L, K) float64, padded with 0
    unit: bool = False  # sparse and every value is 1: skip the multiply
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def integral(self) -> bool:
        return self.idx is not None

    def __len__(self) -> int:
        return int(self.costs.size)

    @property
    def sparse(self) -> bool:
        return self.idx is not None

    @classmethod
    def from_dense(cls, values: np.ndarray, costs: Sequence[float] | np.ndarray) -> PlanSet:
        values = np.ascontiguousarray(values, dtype=np.float64)
        costs = np.asarray(costs, dtype=np.float64)
        if values.ndim != 2 or values.shape[0] == 0:
            raise ValueError(f"plans must be a non-empty (L, dim) matrix, got shape {values.shape}")
        if costs.shape != (values.shape[0],):
            raise ValueError(f"{values.shape[0]} plans but {costs.size} costs")
        values.setflags(write=False)
        return cls(dim=values.shape[1], costs=costs, dense=values)

    @classmethod
    def from_ones(cls, ones: Sequence[np.ndarray], costs: Sequence[float] | np.ndarray, dim: int) -> PlanSet:
        """Sparse plans from the flat indices of their ones (an index twice means a count of 2)."""
        costs = np.asarray(costs, dtype=np.float64)
        if len(ones) == 0 or costs.shape != (len(ones),):
            raise ValueError(f"{len(ones)} plans but {costs.size} costs")
        uniq = []
        for l, raw in enumerate(ones):
            raw = np.asarray(raw, dtype=np.int64).ravel()
            if raw.size and (raw.min() < 0 or raw.max() >= dim):
                raise ValueError(f"plan {l} has an index outside [0, {dim})")
            uniq.append(np.unique(raw, return_counts=True))
        width = max(1, max(u.size for u, _ in uniq))
        idx = np.full((len(ones), width), dim, dtype=np.int64)
        val = np.zeros((len(ones), width), dtype=np.float64)
        for l, (u, c) in enumerate(uniq):
            idx[l, : u.size] = u
            val[l, : u.size] = c
        unit = bool(all((c == 1).all() for _, c in uniq))
        return cls._sparse(dim, costs, idx, val, unit)

    @classmethod
    def from_padded(cls, padded: np.ndarray, costs: Sequence[float] | np.ndarray, dim: int) -> PlanSet:
        """Sparse plans from an (L, K) matrix of flat indices, each row sorted and padded with
        `dim` at its end (`CandidatePlans.padded`); repeated indices are counted."""
        padded = np.asarray(padded)
        costs = np.asarray(costs, dtype=np.float64)
        if padded.ndim != 2 or padded.shape[0] == 0 or costs.shape != (padded.shape[0],):
            raise ValueError(f"{padded.shape[0] if padded.ndim == 2 else 0} plans but {costs.size} costs")
        if padded.size and (padded.min() < 0 or padded.max() > dim):
            bad = int(np.argmax((padded < 0).any(axis=1) | (padded > dim).any(axis=1)))
            raise ValueError(f"plan {bad} has an index outside [0, {dim})")
        if padded.shape[1] > 1:
            step = np.diff(padded, axis=1)
            if (step < 0).any():
                raise ValueError("padded plans must be sorted per row, with the padding at the end")
            if ((step == 0) & (padded[:, 1:] < dim)).any():  # a repeated index: count it
                return cls.from_ones([row[row < dim] for row in padded], costs, dim)
        idx = np.array(padded, dtype=np.int64)  # own copy: the caller's matrix may be a view
        val = (idx < dim).astype(np.float64)
        return cls._sparse(dim, costs, idx, val, True)

    @classmethod
    def from_dense_auto(cls, values: np.ndarray, costs) -> PlanSet:
        """Sparse where the plans are integer-valued and mostly zero, dense otherwise."""
        values = np.asarray(values, dtype=np.float64)
        nnz = np.count_nonzero(values, axis=1)
        integral = bool(np.all(np.isfinite(values)) and np.all(values == np.round(values)))
        if integral and values.shape[1] and nnz.max(initial=0) * 4 <= values.shape[1]:
            width = max(1, int(nnz.max()))
            idx = np.full((values.shape[0], width), values.shape[1], dtype=np.int64)
            val = np.zeros((values.shape[0], width), dtype=np.float64)
            for l in range(values.shape[0]):
                nz = np.flatnonzero(values[l])
                idx[l, : nz.size] = nz
                val[l, : nz.size] = values[l, nz]
            return cls._sparse(values.shape[1], np.asarray(costs, dtype=np.float64), idx, val, bool((val[idx < values.shape[1]] == 1).all()))
        return cls.from_dense(values, costs)

    @classmethod
    def _sparse(cls, dim, costs, idx, val, unit) -> PlanSet:
        for a in (costs, idx, val):
            a.setflags(write=False)
        return cls(dim=dim, costs=costs, idx=idx, val=val, unit=unit)

    def as_dense(self) -> np.ndarray:
        """All plans as an (L, dim) float64 matrix (built once for sparse sets, then cached)."""
        if self.dense is not None:
            return self.dense
        hit = self._cache.get("dense")
        if hit is None:
            hit = np.zeros((len(self), self.dim + 1))
            np.add.at(hit, (np.arange(len(self))[:, None], self.idx), self.val)
            hit = hit[:, : self.dim].copy()
            hit.setflags(write=False)
            self._cache["dense"] = hit
        return hit

    def as_dense_t(self) -> np.ndarray:
        """The plans dims-first, (dim, 1, L), contiguous and cached (how the cores score them)."""
        hit = self._cache.get("dense_t")
        if hit is None:
            hit = np.ascontiguousarray(self.as_dense().T[:, None, :])
            hit.setflags(write=False)
            self._cache["dense_t"] = hit
        return hit

    def vector(self, l: int) -> np.ndarray:
        """Plan l as a dense float64 vector (a fresh array)."""
        if self.dense is not None:
            return self.dense[l].copy()
        out = np.zeros(self.dim + 1)
        out[self.idx[l]] += self.val[l]
        return out[: self.dim]

    def add_to(self, target: np.ndarray, l: int, sign: float = 1.0) -> None:
        """target += sign·plan l, in place, touching only the plan's non-zeros when sparse."""
        if self.dense is not None:
            if sign > 0:
                target += self.dense[l]
            else:
                target -= self.dense[l]
            return
        keep = self.idx[l] < self.dim
        if sign > 0:
            target[self.idx[l][keep]] += self.val[l][keep]
        else:
            target[self.idx[l][keep]] -= self.val[l][keep]

    def constants(self, model: GlobalCost) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Σp, Σp², Σg·p) per plan, cached per cost model."""
        key = id(model)
        hit = self._cache.get(key)
        if hit is not None and hit[0] is model:
            return hit[1]
        if self.dense is not None:
            consts = model.moments(self.dense)
        else:
            g = np.zeros(self.dim + 1)
            if model.goal is not None:
                g[: self.dim] = model.goal
            s1 = self.val.sum(axis=-1)
            s2 = (self.val * self.val).sum(axis=-1)
            sg = (g[self.idx] * self.val).sum(axis=-1)
            consts = (s1, s2, sg)
        self._cache[key] = (model, consts)
        return consts
