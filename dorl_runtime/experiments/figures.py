"""Matplotlib figures of a study (Agg backend, PNG files), like the paper's.

- `<study>.png`: every SPEC §2 metric against the varied parameter, one line per method, a band
  of ± one std over seeds;
- `<study>-trajectories.png`: the drones' cells in the first periods of seed 0, per method
  (the first point of the study);
- `<study>-battery.png`: battery left after each period (mean ± std over seeds);
- `<study>-stations.png`: energy recharged per charging station (kJ, mean over seeds);
- `training-<run>.png`: a training run's curves from its train.csv (reward, overall, entropy).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from dorl_runtime.env.metrics import METRIC_NAMES
from dorl_runtime.experiments.results import StudyResult

COLOURS = {"do-rl": "tab:red", "epos": "tab:blue", "mappo": "tab:green", "greedy": "tab:grey"}


def _plt():
    # matplotlib: ~1 s of import, paid only when a figure is drawn (not by `dorl demo --no-figures`)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after use("Agg"): no display needed

    return plt


def metrics_figure(res: StudyResult, path: Path) -> Path:
    plt = _plt()
    xs = list(dict.fromkeys(s["x"] for s in res.summary))
    methods = list(dict.fromkeys(s["method"] for s in res.summary))
    numeric = all(x.replace(".", "", 1).isdigit() for x in xs)
    pos = np.array([float(x) for x in xs]) if numeric else np.arange(len(xs))
    fig, axes = plt.subplots(2, 4, figsize=(16, 7))
    for ax, m in zip(axes.flat, METRIC_NAMES):
        for meth in methods:
            by = {s["x"]: s for s in res.summary if s["method"] == meth}
            mean = np.array([by[x][f"{m}_mean"] for x in xs])
            std = np.array([by[x][f"{m}_std"] for x in xs])
            c = COLOURS.get(meth)
            ax.plot(pos, mean, "o-", color=c, label=meth)
            ax.fill_between(pos, mean - std, mean + std, color=c, alpha=0.2)
        ax.set_title(m)
        ax.set_xticks(pos, xs)
        ax.set_xlabel(res.study.parameter)
        ax.grid(alpha=0.3)
    axes.flat[-1].axis("off")
    axes.flat[0].legend()
    fig.suptitle(f"{res.study.description} — mean ± std over seeds (eval split)")
    return _save(plt, fig, path)


def _save(plt, fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _first_point(res: StudyResult) -> tuple[object, list[str]]:
    """The study's first value of its parameter, and the methods run there (figures show it)."""
    first = res.summary[0]["x"] if res.summary else None
    return first, [m for (x, m) in res.episodes if x == first]


def trajectories_figure(res: StudyResult, path: Path, periods: int = 2) -> Path | None:
    plt = _plt()
    first, methods = _first_point(res)
    if not methods:
        return None
    row0 = next(r for r in res.rows if r["x"] == first)
    side = int(round(np.sqrt(row0["cells"])))
    fig, axes = plt.subplots(1, len(methods), figsize=(4.2 * len(methods), 4.4), squeeze=False)
    for ax, meth in zip(axes[0], methods):
        ep = res.episodes[(first, meth)][0]
        ax.set_xlim(-0.5, side - 0.5)
        ax.set_ylim(side - 0.5, -0.5)  # row 0 to the north
        ax.set_xticks(range(side))
        ax.set_yticks(range(side))
        ax.grid(alpha=0.3)
        cmap = plt.get_cmap("tab20")
        for k, o in enumerate(ep.outcomes[:periods]):
            for u, v in enumerate(o.visits):
                v = np.asarray(v)
                r, c = np.divmod(v, side)
                jit = 0.12 * (k - (periods - 1) / 2)
                ax.plot(c + jit, r + jit, color=cmap(u % 20), alpha=0.8, lw=1.2,
                        ls="-" if k == 0 else "--")
                ax.plot(c[:1] + jit, r[:1] + jit, "s", color=cmap(u % 20), ms=4)
        ax.set_title(f"{meth}: periods 1–{periods} (seed {ep.seed})\nsolid = period 1, dashed = 2")
    fig.suptitle(f"drone trajectories, {res.study.parameter} = {first}")
    return _save(plt, fig, path)


def battery_figure(res: StudyResult, path: Path) -> Path | None:
    plt = _plt()
    first, methods = _first_point(res)
    if not methods:
        return None
    fig, ax = plt.subplots(figsize=(6, 4))
    for meth in methods:
        per = np.array([[o.metrics.battery_left for o in ep.outcomes] for ep in res.episodes[(first, meth)]])
        t = np.arange(1, per.shape[1] + 1)
        mean, std = per.mean(0), per.std(0)
        c = COLOURS.get(meth)
        ax.plot(t, mean, "o-", color=c, label=meth)
        ax.fill_between(t, mean - std, mean + std, color=c, alpha=0.2)
    ax.set_xlabel("period")
    ax.set_ylabel("battery left after the period (fraction)")
    ax.set_title(f"battery left per period, {res.study.parameter} = {first}")
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(plt, fig, path)


def stations_figure(res: StudyResult, path: Path) -> Path | None:
    plt = _plt()
    first, methods = _first_point(res)
    if not methods:
        return None
    fig, ax = plt.subplots(figsize=(6, 4))
    width = 0.8 / len(methods)
    for i, meth in enumerate(methods):
        e = np.array([ep.station_energy_j() for ep in res.episodes[(first, meth)]]) / 1e3
        pos = np.arange(e.shape[1]) + (i - (len(methods) - 1) / 2) * width
        ax.bar(pos, e.mean(0), width, yerr=e.std(0), color=COLOURS.get(meth), label=meth)
    ax.set_xlabel("charging station")
    ax.set_ylabel("energy recharged per episode (kJ)")
    ax.set_title(f"energy per charging station, {res.study.parameter} = {first}")
    ax.legend()
    return _save(plt, fig, path)


def training_figure(run: Path, path: Path) -> Path | None:
    """Curves of a `dorl train` run folder: episode reward, training overall, entropy; eval
    overall when the run has an eval.csv."""
    plt = _plt()
    p = run / "train.csv"
    if not p.exists():
        return None
    with p.open(newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return None
    ep = np.array([int(r["episode"]) for r in rows])

    def col(name: str) -> np.ndarray:
        return np.array([float(r[name]) if r.get(name) not in (None, "") else np.nan for r in rows])

    def smooth(v: np.ndarray, k: int = 10) -> np.ndarray:
        k = max(1, min(k, len(v)))
        return np.convolve(v, np.ones(k) / k, mode="valid"), ep[k - 1 :]

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for ax, name in zip(axes, ("reward", "overall", "entropy")):
        v = col(name)
        ax.plot(ep, v, color="0.7", lw=0.8, label="per update")
        s, e = smooth(v)
        ax.plot(e, s, color="tab:red", label="moving mean (10 updates)")
        ax.set_xlabel("training episode")
        ax.set_title(name if name != "overall" else "overall (training episodes)")
        ax.grid(alpha=0.3)
    ev = run / "eval.csv"
    if ev.exists():
        with ev.open(newline="") as f:
            er = list(csv.DictReader(f))
        if er:
            axes[1].errorbar([int(r["episode"]) for r in er], [float(r["overall_mean"]) for r in er],
                             yerr=[float(r["overall_std"]) for r in er], fmt="o-", color="tab:blue",
                             label="eval split")
    axes[0].legend()
    axes[1].legend()
    fig.suptitle(f"training curves: {run}")
    return _save(plt, fig, path)


def study_figures(res: StudyResult, out: Path) -> list[Path]:
    name = res.study.name
    made = [metrics_figure(res, out / f"{name}.png"), trajectories_figure(res, out / f"{name}-trajectories.png"),
            battery_figure(res, out / f"{name}-battery.png"), stations_figure(res, out / f"{name}-stations.png")]
    for run in res.runs:
        made.append(training_figure(run, out / f"training-{run.name}.png"))
    return [p for p in made if p is not None]
