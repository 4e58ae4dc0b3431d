"""A study's results: per-seed rows, their summaries, the p-values, and the CSV and markdown
they are written as.

Summaries are mean and population std over seeds; p-values are two-sided Mann-Whitney U tests
(scipy.stats.mannwhitneyu) between DO-RL's per-seed values and each baseline's, with the paired
Wilcoxon signed-rank test beside them.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dorl_runtime.env.metrics import METRIC_NAMES
from dorl_runtime.experiments.studies import Study


@dataclass
class StudyResult:
    study: Study
    rows: list[dict[str, Any]]  # one per (point, method, seed)
    summary: list[dict[str, Any]]  # one per (point, method)
    pvalues: list[dict[str, Any]]  # one per (point, baseline, metric)
    episodes: dict[tuple[str, str], list]  # (point label, method) → EpisodeResults
    notes: list[str]
    runs: list[Path]  # training runs made here (for training curves)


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
    # scipy.stats: ~1 s of import, paid only when p-values are computed (not by `dorl --help`)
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
