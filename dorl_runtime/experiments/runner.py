"""Running a study: testbeds, policies and every method over seeds, through the very
`dorl evaluate` methods (`methods.registry.evaluate`).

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

import json
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dorl_runtime.config import build_config
from dorl_runtime.coordinator.learner_config import build_learner_config
from dorl_runtime.policy.numpy_policy import NumpyPolicy, PolicyFileError
from dorl_runtime.env.timeslot import TimeslotWorld
from dorl_runtime.env.traffic.testbed import load_testbed
from dorl_runtime.env.world import World
from dorl_runtime.experiments import figures
from dorl_runtime.experiments.results import StudyResult, markdown_table, pvalues, summarise_rows, write_csv
from dorl_runtime.experiments.studies import Point, Study
from dorl_runtime.logs import get_logger
from dorl_runtime.methods.evaluation import EvalRequest, MethodError, shipped_checkpoint
from dorl_runtime.methods.catalog import COMPARED, LEARNING_METHODS
from dorl_runtime.methods.registry import METHODS, evaluate

CITY_M = 1600.0  # side of the generated grid city's window (`dorl traffic build --source grid`)

log = get_logger("experiment")


@dataclass
class Settings:
    out: Path
    quick: bool = False
    seeds: int = 5
    methods: tuple[str, ...] = COMPARED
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
        return TimeslotWorld(cfg, values).obs_dim
    return World(cfg, values).obs_dim


def policy_for(method: str, cfg, values, st: Settings, cache: dict) -> tuple[Path | None, str]:
    """(checkpoint path or None for the shipped one, description) of a policy that fits cfg."""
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
    stale = _cached_differs(run / "policy.npz", cfg, n)
    if stale:
        log.warning("no shipped policy fits; training one here", method=method, why=why, episodes=n, out=str(run),
                    cached=stale)
        train_policy(method, cfg, values, run, n, st.selector)
    cache[key] = (run / "policy.npz", f"trained here ({n} episodes; {why})")
    return cache[key]


def _fits(path: Path, method: str, cfg, values) -> bool:
    """Whether the policy file reads this scenario's observations (else a fitting one is found)."""
    try:
        NumpyPolicy.load(path).check_fits(_obs_dim(method, cfg, values), cfg.drones)
    except PolicyFileError:
        return False
    return True


def _cached_differs(path: Path, cfg, episodes: int) -> str:
    """Why the policy cached at `path` cannot stand for one trained here on cfg for `episodes`
    ('' when it can): a cache trained on another scenario (an earlier default, say) would
    otherwise be evaluated as if it were this one's."""
    if not path.exists():
        return "none"
    try:
        meta = NumpyPolicy.load(path).meta
    except PolicyFileError as err:
        return f"unreadable ({err})"
    if meta.get("training", {}).get("episodes") != episodes:
        return f"{meta.get('training', {}).get('episodes')} episodes, not {episodes}"
    want = cfg.model_copy(update={"split": "train"}).model_dump(mode="json", exclude_computed_fields=True)
    if _same_files(meta.get("env", {}).get("scenario")) != _same_files(want):
        return "trained on another scenario configuration"
    return ""


def _same_files(scenario: Any) -> Any:
    """The scenario with a testbed file named by its absolute path: `--out out/x` and `--out
    /abs/out/x` name the same built testbed."""
    if isinstance(scenario, dict) and str(scenario.get("testbed", "")).endswith(".npz"):
        return {**scenario, "testbed": str(Path(scenario["testbed"]).resolve())}
    return scenario


def _episodes_of(path: Path) -> str:
    return str(NumpyPolicy.load(path).meta.get("training", {}).get("episodes", "?"))


def train_policy(method: str, cfg, values, run: Path, episodes: int, selector: str = "auto") -> dict[str, Any]:
    """Train `method` for `episodes` with the learner's defaults (MAPPO: minibatch 1920, one
    per epoch, as the shipped run) and the trainer of `dorl train`; the run folder gets train.csv, policy.npz."""
    fields: dict[str, Any] = {"episodes": episodes, "eval_interval": 0, "workers": 0,
                              "checkpoint_interval": max(episodes, 1)}
    if method == "mappo":
        fields["minibatch"] = 1920
    learner = build_learner_config(fields, "experiment")
    cfg = cfg.model_copy(update={"split": "train"})
    t0 = time.perf_counter()
    trainer = METHODS[method].build_trainer(cfg, learner, values, out_dir=run, selector=selector, tensorboard=False)
    try:
        trainer.train()
    finally:
        trainer.close()
    info = {"method": method, "episodes": trainer.episode, "wall_s": round(time.perf_counter() - t0, 1)}
    (run / "experiment-train.json").write_text(json.dumps(info, indent=2))
    return info


# -- running ------------------------------------------------------------------------------------


def run_study(study: Study, st: Settings, checkpoints: dict[str, Path] | None = None) -> StudyResult:
    """Every method at every point of the study; `checkpoints` forces a policy per method."""
    rows: list[dict[str, Any]] = []
    episodes: dict[tuple[str, str], list] = {}
    notes: list[str] = []
    cache: dict = {}
    for point in study.points(st.quick):
        cfg = scenario_for(point, st)
        values = load_testbed(cfg.testbed).values
        for method in st.methods:
            ckpt, policy = (None, "-")
            if method in LEARNING_METHODS and checkpoints and method in checkpoints and _fits(checkpoints[method], method, cfg, values):
                ckpt = checkpoints[method]
                policy = f"given ({ckpt}, {_episodes_of(ckpt)} episodes)"
            elif method in LEARNING_METHODS:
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


def write_study(res: StudyResult, out: Path) -> list[Path]:
    """The study's CSV files (rows, summary, p-values), its markdown table and its figures."""
    name = res.study.name
    write_csv(out / f"{name}.csv", res.rows)
    write_csv(out / f"{name}_summary.csv", res.summary)
    if res.pvalues:
        write_csv(out / f"{name}_pvalues.csv", res.pvalues)
    (out / f"{name}.md").write_text(f"# {res.study.description}\n\n{markdown_table(res)}\n\n"
                                    + "".join(f"- {n}\n" for n in res.notes))
    return figures.study_figures(res, out)
