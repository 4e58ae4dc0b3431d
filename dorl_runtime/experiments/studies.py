"""The studies of the paper's §6 and the machinery that runs them.

A study varies one parameter (drones, periods, cells, stations, testbed, drones with N = 4U) and
runs each method for seeds 0..K−1 on the evaluation split of a testbed, through the very
`dorl evaluate` methods (`coordinator.methods.evaluate`). Results are per-seed rows; summaries are
mean and population std over seeds; p-values are two-sided Mann-Whitney U tests
(scipy.stats.mannwhitneyu) between DO-RL's per-seed values and each baseline's.

Testbeds other than the shipped 8×8 ones (10×10 cells, 6×6 … 14×14 for the fixed-density study)
are built here with the project's own pipeline: the generated grid city is simulated once
(`dorl traffic build --source grid --keep-dir`), then counted again on the same 1600 m window
with a smaller cell (`dorl traffic build --net … --routes … --cell C`), cached in OUT/testbeds.

Policies: DO-RL's and MAPPO's observations do not depend on the number of drones, so the shipped
checkpoints serve every scenario on the basic map (8×8 cells, 4 stations). A scenario whose
observation size differs (9 stations, other cell counts) needs a policy trained for it: the
study trains one with `dorl train`'s trainer (budget `train_episodes`, short in --quick) into
OUT/policies and records which policy each row used (column `policy`).
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dorl_runtime.env.metrics import METRIC_NAMES
from dorl_runtime.logs import get_logger

METHODS = ("do-rl", "epos", "mappo", "greedy")
LEARNED = ("do-rl", "mappo")
CITY_M = 1600.0  # side of the generated grid city's window (`dorl traffic build --source grid`)

log = get_logger("experiment")


@dataclass(frozen=True)
class Point:
    """One value of the varied parameter: the scenario fields it sets and the testbed it needs."""

    label: str  # the x value as shown
    x: float | str
    drones: int = 16
    periods: int = 8
    stations: int = 4
    side: int = 8  # cells per side
    variant: str = "dense"
    cfg: Any = None  # a ready ScenarioConfig (dorl demo): used as is, the fields above are ignored


@dataclass(frozen=True)
class Study:
    name: str
    parameter: str  # axis label
    description: str
    points: Callable[[bool], list[Point]]  # quick → points
    paper: str  # where in the paper


def _density(quick: bool) -> list[Point]:
    us = (8, 16) if quick else (8, 16, 24, 32, 40, 48, 56, 64)
    return [Point(str(u), u, drones=u, periods=4 if quick else 8) for u in us]


def _periods(quick: bool) -> list[Point]:
    ts = (2, 4) if quick else (4, 6, 8, 10, 12, 14, 16)
    return [Point(str(t), t, periods=t, drones=8 if quick else 16) for t in ts]


def _cells(quick: bool) -> list[Point]:
    return [Point(str(s * s), s * s, side=s, drones=8 if quick else 16, periods=4 if quick else 8) for s in (8, 10)]


def _stations(quick: bool) -> list[Point]:
    return [Point(str(m), m, stations=m, drones=8 if quick else 16, periods=4 if quick else 8) for m in (4, 9)]


def _vehicles(quick: bool) -> list[Point]:
    return [Point(v, v, variant=v, drones=8 if quick else 16, periods=4 if quick else 8) for v in ("dense", "sparse")]


def _fixed_density(quick: bool) -> list[Point]:
    us = (9, 16) if quick else (9, 16, 25, 36, 49)
    return [Point(str(u), u, drones=u, side=int(round(math.sqrt(4 * u))), periods=4 if quick else 8) for u in us]


def _overall(quick: bool) -> list[Point]:
    kw = {"drones": 8, "periods": 4} if quick else {}
    return [Point(v, v, variant=v, **kw) for v in ("dense", "sparse")]


STUDIES: dict[str, Study] = {
    s.name: s
    for s in (
        Study("density", "drones U", "drone density: 8…64 drones on 64 cells", _density, "§6.3, Fig. 5"),
        Study("periods", "periods T", "number of periods per episode: 4…16", _periods, "§6.3, Fig. 6"),
        Study("cells", "cells N", "map size: 64 and 100 cells (1600 m city, 200 m and 160 m cells)", _cells, "§6.3"),
        Study("stations", "stations M", "charging stations: 4 and 9", _stations, "§6.3"),
        Study("vehicles", "testbed", "vehicle density: the dense and the sparse testbed", _vehicles, "§6.3"),
        Study("fixed-density", "drones U (N = 4U)", "fixed drone density: 9…49 drones, N = 4U cells",
              _fixed_density, "§6.3"),
        Study("overall", "testbed", "overall performance (§6.4): 16 drones, 8 periods, 64 cells, 4 stations",
              _overall, "§6.4, Table"),
    )
}


@dataclass
class Settings:
    out: Path
    quick: bool = False
    seeds: int = 5
    methods: tuple[str, ...] = METHODS
    train_episodes: dict[str, int] = field(default_factory=lambda: {"do-rl": 400, "mappo": 80})
    testbed_periods: int = 100  # periods of a testbed built here (the shipped ones have 100)
    simulate_periods: int | None = None  # simulate only this many, tile the rest (--quick: 4)
    selector: str = "auto"
    first_seed: int = 0
    train_missing: bool = True  # train a policy when none fits (else MethodError)


# -- testbeds -----------------------------------------------------------------------------------


def _dorl(*args: str) -> None:
    proc = subprocess.run([sys.executable, "-m", "dorl_runtime", "--log-level", "warning", *args],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"dorl {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")


def testbed_for(point: Point, st: Settings) -> tuple[str, float]:
    """(testbed name or path, cell side in metres) for the point's map."""
    if point.side == 8:
        return point.variant, CITY_M / 8
    cell = float(round(CITY_M / point.side))  # whole metres: the window (side·cell ≈ 1600 m) is an exact multiple
    d = st.out / "testbeds"
    path = d / f"{point.variant}-{point.side}x{point.side}-p{st.testbed_periods}.npz"
    if path.exists():
        return str(path), cell
    d.mkdir(parents=True, exist_ok=True)
    sim = min(st.simulate_periods or st.testbed_periods, st.testbed_periods)
    keep = d / f"city-{point.variant}-p{sim}"
    if not (keep / "city.net.xml").exists():
        log.info("simulating the grid city", variant=point.variant, periods=sim)
        _dorl("traffic", "build", "--source", "grid", "--variant", point.variant, "--periods", str(sim),
              "--keep-dir", str(keep), "--out", str(d / f"{point.variant}-8x8-p{sim}.npz"), "--no-progress")
    log.info("counting on smaller cells", side=point.side, cell_m=round(cell, 2), periods=st.testbed_periods,
             simulated=sim)
    tile = ["--max-minutes", str(30 * sim)] if sim < st.testbed_periods else []
    _dorl("traffic", "build", "--net", str(keep / "city.net.xml"), "--routes", str(keep / "city.rou.xml"),
          "--size", f"{point.side * cell:g}", "--cell", f"{cell:g}", "--periods", str(st.testbed_periods), *tile,
          "--out", str(path), "--no-progress")
    return str(path), cell


def scenario_for(point: Point, st: Settings):
    from dorl_runtime.config import build_config

    if point.cfg is not None:
        return point.cfg.model_copy(update={"split": "eval"})
    testbed, cell = testbed_for(point, st)
    return build_config({
        "drones": point.drones, "periods": point.periods, "stations": point.stations, "testbed": testbed,
        "grid": {"rows": point.side, "cols": point.side, "cell_m": cell}, "split": "eval",
    }, "experiment")


# -- policies -----------------------------------------------------------------------------------


def _obs_dim(method: str, cfg, values) -> int:
    if method == "mappo":
        from dorl_runtime.env.timeslot import TimeslotWorld

        return TimeslotWorld(cfg, values).obs_dim
    from dorl_runtime.env.world import World

    return World(cfg, values).obs_dim


def policy_for(method: str, cfg, values, st: Settings, cache: dict) -> tuple[Path | None, str]:
    """(checkpoint path or None for the shipped one, description) of a policy that fits cfg."""
    from dorl_runtime.coordinator.methods import MethodError, shipped_checkpoint
    from dorl_runtime.coordinator.numpy_policy import NumpyPolicy, PolicyFileError

    dim = _obs_dim(method, cfg, values)
    try:
        shipped = NumpyPolicy.load(shipped_checkpoint(method))
        shipped.check_fits(dim, cfg.drones)
        eps = shipped.meta.get("training", {}).get("episodes", "?")
        return None, f"shipped ({eps} episodes)"
    except (MethodError, PolicyFileError) as err:
        why = str(err).split(";")[0]
    key = (method, cfg.grid.rows, cfg.grid.cols, cfg.stations, cfg.testbed)
    if key in cache:
        return cache[key]
    if not st.train_missing:
        raise MethodError(why)
    n = st.train_episodes[method]
    run = st.out / "policies" / f"{method}-{cfg.grid.rows}x{cfg.grid.cols}-m{cfg.stations}-{Path(cfg.testbed).stem}"
    if not (run / "policy.npz").exists():
        log.warning("no shipped policy fits; training one here", method=method, why=why, episodes=n, out=str(run))
        train_policy(method, cfg, values, run, n, st.selector)
    cache[key] = (run / "policy.npz", f"trained here ({n} episodes; {why})")
    return cache[key]


def _fits(path: Path, method: str, cfg, values) -> bool:
    """Whether the policy file reads this scenario's observations (else a fitting one is found)."""
    from dorl_runtime.coordinator.numpy_policy import NumpyPolicy, PolicyFileError

    try:
        NumpyPolicy.load(path).check_fits(_obs_dim(method, cfg, values), cfg.drones)
    except PolicyFileError:
        return False
    return True


def _episodes_of(path: Path) -> str:
    from dorl_runtime.coordinator.numpy_policy import NumpyPolicy

    return str(NumpyPolicy.load(path).meta.get("training", {}).get("episodes", "?"))


def train_policy(method: str, cfg, values, run: Path, episodes: int, selector: str = "auto") -> dict[str, Any]:
    """Train `method` for `episodes` with the learner's defaults (MAPPO: minibatch 1920, one
    per epoch, as the shipped run) and the trainer of `dorl train`; the run folder gets train.csv, policy.npz."""
    import dorl_runtime.coordinator.mappo  # noqa: F401  (registers mappo)
    from dorl_runtime.coordinator.learner_config import build_learner_config
    from dorl_runtime.coordinator.methods import TRAIN_METHODS

    fields: dict[str, Any] = {"episodes": episodes, "eval_interval": 0, "workers": 0,
                              "checkpoint_interval": max(episodes, 1)}
    if method == "mappo":
        fields["minibatch"] = 1920
    learner = build_learner_config(fields, "experiment")
    cfg = cfg.model_copy(update={"split": "train"})
    t0 = time.perf_counter()
    trainer = TRAIN_METHODS[method](cfg, learner, values, out_dir=run, selector=selector, tensorboard=False)
    try:
        trainer.train()
    finally:
        trainer.close()
    info = {"method": method, "episodes": trainer.episode, "wall_s": round(time.perf_counter() - t0, 1)}
    (run / "experiment-train.json").write_text(json.dumps(info, indent=2))
    return info


# -- running ------------------------------------------------------------------------------------


@dataclass
class StudyResult:
    study: Study
    rows: list[dict[str, Any]]  # one per (point, method, seed)
    summary: list[dict[str, Any]]  # one per (point, method)
    pvalues: list[dict[str, Any]]  # one per (point, baseline, metric)
    episodes: dict[tuple[str, str], list]  # (point label, method) → EpisodeResults
    notes: list[str]
    runs: list[Path]  # training runs made here (for training curves)


def run_study(study: Study, st: Settings, checkpoints: dict[str, Path] | None = None) -> StudyResult:
    """Every method at every point of the study; `checkpoints` forces a policy per method."""
    import dorl_runtime.coordinator.mappo  # noqa: F401  (registers mappo)
    from dorl_runtime.coordinator.methods import EvalRequest, evaluate
    from dorl_runtime.env.traffic.testbed import load_testbed

    rows: list[dict[str, Any]] = []
    episodes: dict[tuple[str, str], list] = {}
    notes: list[str] = []
    cache: dict = {}
    for point in study.points(st.quick):
        cfg = scenario_for(point, st)
        values = load_testbed(cfg.testbed).values
        for method in st.methods:
            ckpt, policy = (None, "-")
            if method in LEARNED and checkpoints and method in checkpoints and _fits(checkpoints[method], method, cfg, values):
                ckpt = checkpoints[method]
                policy = f"given ({ckpt}, {_episodes_of(ckpt)} episodes)"
            elif method in LEARNED:
                from dorl_runtime.coordinator.methods import MethodError

                try:
                    ckpt, policy = policy_for(method, cfg, values, st, cache)
                except MethodError as err:
                    notes.append(f"{point.label}/{method}: skipped, {err}")
                    continue
            t0 = time.perf_counter()
            req = EvalRequest(cfg=cfg, values=values, seeds=tuple(range(st.first_seed, st.first_seed + st.seeds)), checkpoint=ckpt, selector=st.selector)
            res = evaluate(method, req)["results"]
            log.info("evaluated", study=study.name, point=point.label, method=method, seeds=st.seeds,
                     seconds=round(time.perf_counter() - t0, 1))
            episodes[(point.label, method)] = res
            for r in res:
                m = r.mean_metrics()
                rows.append({"study": study.name, "x": point.label, "method": method, "seed": r.seed,
                             "drones": cfg.drones, "periods": cfg.periods, "cells": cfg.grid.rows * cfg.grid.cols,
                             "stations": cfg.stations, "testbed": Path(cfg.testbed).stem, "policy": policy, **m})
            if policy.startswith("trained here"):
                notes.append(f"{point.label}/{method}: policy {policy}")
    notes = sorted(set(notes))
    runs = sorted({Path(p).parent for p, _ in cache.values()})
    return StudyResult(study, rows, summarise_rows(rows), pvalues(rows), episodes, notes, runs)


def summarise_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    keys = list(dict.fromkeys((r["x"], r["method"]) for r in rows))
    for x, method in keys:
        sel = [r for r in rows if r["x"] == x and r["method"] == method]
        row: dict[str, Any] = {"x": x, "method": method, "seeds": len(sel), "policy": sel[0]["policy"]}
        for m in METRIC_NAMES:
            v = np.array([r[m] for r in sel])
            row[f"{m}_mean"], row[f"{m}_std"] = float(v.mean()), float(v.std())
        out.append(row)
    return out


def pvalues(rows: list[dict[str, Any]], reference: str = "do-rl") -> list[dict[str, Any]]:
    """Two-sided Mann-Whitney U between the reference's per-seed values and each other method's
    (`p_value`, what the paper reports), and — since seed k is the same episode start for every
    method — the paired two-sided Wilcoxon signed-rank test (`p_wilcoxon_paired`)."""
    from scipy.stats import mannwhitneyu, wilcoxon

    out = []
    xs = list(dict.fromkeys(r["x"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    if reference not in methods:
        return out
    for x in xs:
        ref = {m: [r[m] for r in rows if r["x"] == x and r["method"] == reference] for m in METRIC_NAMES}
        for other in methods:
            if other == reference:
                continue
            for m in METRIC_NAMES:
                b = [r[m] for r in rows if r["x"] == x and r["method"] == other]
                a = ref[m]
                if len(a) < 1 or len(b) < 1:
                    continue
                if np.ptp(np.concatenate([a, b])) == 0:
                    p = 1.0  # all values equal: no evidence of a difference
                else:
                    p = float(mannwhitneyu(a, b, alternative="two-sided").pvalue)
                # the same seed is the same episode start for every method: a paired test too
                sa = [r["seed"] for r in rows if r["x"] == x and r["method"] == reference]
                sb = [r["seed"] for r in rows if r["x"] == x and r["method"] == other]
                pw = float("nan")
                if sa == sb and len(a) > 1:
                    d = np.asarray(a) - np.asarray(b)
                    pw = 1.0 if not np.any(d) else float(wilcoxon(a, b).pvalue)
                ma, mb = float(np.mean(a)), float(np.mean(b))
                rel = (ma - mb) / abs(mb) if mb != 0 else float("nan")
                out.append({"x": x, "method": reference, "baseline": other, "metric": m, "mean": ma,
                            "baseline_mean": mb, "relative": rel, "p_value": p, "p_wilcoxon_paired": pw, "n": len(a), "n_baseline": len(b)})
    return out


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cols = list(dict.fromkeys(k for r in rows for k in r))
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})


def markdown_table(res: StudyResult, metrics: tuple[str, ...] = ("overall", "efficiency", "accuracy", "energy",
                                                                   "mismatch", "coverage", "battery_left")) -> str:
    """The summary as a markdown table (mean ± std), with DO-RL's lead in `overall` over each
    baseline — absolute, and relative to |baseline| (which overstates it when the baseline is
    near 0 or negative: `overall` = Eff + Acc − E can be) — and its Mann-Whitney p-value."""
    lines = [f"| {res.study.parameter} | method | " + " | ".join(metrics) + " | DO-RL − method, overall (relative) | p Mann-Whitney | p Wilcoxon paired |",
             "|---|---|" + "---|" * (len(metrics) + 3)]
    pv = {(p["x"], p["baseline"], p["metric"]): p for p in res.pvalues}
    for s in res.summary:
        cells = [f"{s[f'{m}_mean']:.4f} ± {s[f'{m}_std']:.4f}" for m in metrics]
        p = pv.get((s["x"], s["method"], "overall"))
        gain = f"{p['mean'] - p['baseline_mean']:+.4f} ({100 * p['relative']:+.1f} %)" if p else "—"
        pval = f"{p['p_value']:.3g} | {p['p_wilcoxon_paired']:.3g}" if p else "— | —"
        lines.append(f"| {s['x']} | {s['method']} | " + " | ".join(cells) + f" | {gain} | {pval} |")
    return "\n".join(lines)


def write_study(res: StudyResult, out: Path) -> list[Path]:
    from dorl_runtime.experiments import figures

    name = res.study.name
    write_csv(out / f"{name}.csv", res.rows)
    write_csv(out / f"{name}_summary.csv", res.summary)
    if res.pvalues:
        write_csv(out / f"{name}_pvalues.csv", res.pvalues)
    (out / f"{name}.md").write_text(f"# {res.study.description}\n\n{markdown_table(res)}\n\n"
                                    + "".join(f"- {n}\n" for n in res.notes))
    return figures.study_figures(res, out)
