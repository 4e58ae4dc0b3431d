"""`dorl experiment`: a quick study end to end (real testbed build, short training), and the
p-values against scipy."""

import csv
import json
import os

import numpy as np
import pytest
from scipy.stats import mannwhitneyu

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.experiments import runner
from dorl_runtime.experiments.results import pvalues, summarise_rows
from dorl_runtime.policy.numpy_policy import NumpyPolicy
from dorl_runtime.experiments.studies import STUDIES
from dorl_runtime.env.metrics import METRIC_NAMES
from dorl_runtime.env.traffic.testbed import load_testbed
from cli_helpers import dorl as _dorl


def dorl(*args, check=True):
    return _dorl(*args, check=check, timeout=400)


def test_every_study_of_the_issue_is_there():
    assert set(STUDIES) == {"density", "periods", "cells", "stations", "vehicles", "fixed-density", "overall"}
    full = {n: [p.x for p in s.points(False)] for n, s in STUDIES.items()}
    assert full["density"][0] == 8 and full["density"][-1] == 64
    assert full["periods"][0] == 4 and full["periods"][-1] == 16
    assert full["cells"] == [64, 100] and full["stations"] == [4, 9]
    assert [p.side ** 2 for p in STUDIES["fixed-density"].points(False)] == [4 * u for u in full["fixed-density"]]
    o = STUDIES["overall"].points(False)
    assert [(p.drones, p.periods, p.side, p.stations) for p in o] == [(16, 8, 8, 4)] * 2
    assert [p.variant for p in o] == ["dense", "sparse"]


def test_pvalues_are_scipys_mann_whitney_and_summaries_are_mean_std():
    rng = np.random.default_rng(0)
    rows = [{"x": "a", "method": m, "seed": s, "policy": "-", **{k: float(rng.normal(i)) for k in METRIC_NAMES}}
            for i, m in enumerate(("do-rl", "epos")) for s in range(6)]
    pv = {(p["baseline"], p["metric"]): p for p in pvalues(rows)}
    a = [r["overall"] for r in rows if r["method"] == "do-rl"]
    b = [r["overall"] for r in rows if r["method"] == "epos"]
    assert pv[("epos", "overall")]["p_value"] == pytest.approx(mannwhitneyu(a, b, alternative="two-sided").pvalue)
    s = {r["method"]: r for r in summarise_rows(rows)}
    assert s["epos"]["overall_mean"] == pytest.approx(np.mean(b)) and s["epos"]["overall_std"] == pytest.approx(np.std(b))


def test_quick_cells_study_builds_a_100_cell_testbed_trains_and_writes_everything(tmp_path):
    out = tmp_path / "cells"
    proc = dorl("--log-level", "warning", "experiment", "cells", "--quick", "--seeds", "2", "--out", str(out),
                "--methods", "do-rl,epos,greedy", "--train-episodes", "8", "--testbed-periods", "20", "--json")
    report = json.loads(proc.stdout)["cells"]
    tb = load_testbed(next((out / "testbeds").glob("dense-10x10-*.npz")))
    assert tb.values.shape[1:] == (100, 30) and (tb.rows, tb.cols) == (10, 10)
    with (out / "cells.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert {(r["cells"], r["method"]) for r in rows} == {(c, m) for c in ("64", "100") for m in ("do-rl", "epos", "greedy")}
    assert len(rows) == 2 * 3 * 2
    # no shipped policy reads 100-cell observations: a policy trained here, and said so
    assert any("100/do-rl: policy trained here (8 episodes" in n for n in report["notes"])
    assert all(r["policy"].startswith("trained here") for r in rows if r["method"] == "do-rl" and r["cells"] == "100")
    with (out / "cells_pvalues.csv").open() as f:
        pv = list(csv.DictReader(f))
    assert {(p["x"], p["baseline"]) for p in pv if p["metric"] == "overall"} == {
        (x, b) for x in ("64", "100") for b in ("epos", "greedy")}
    assert all(0 <= float(p["p_value"]) <= 1 for p in pv)
    for f in ("cells.png", "cells-trajectories.png", "cells-battery.png", "cells-stations.png", "cells.md"):
        assert (out / f).stat().st_size > 0, f
    assert list(out.glob("training-do-rl-10x10-*.png"))
    # the cached policy stands for this scenario and budget only: another one is trained afresh
    cached = next((out / "policies").glob("do-rl-10x10-*")) / "policy.npz"
    cfg = ScenarioConfig.model_validate(NumpyPolicy.load(cached).meta["env"]["scenario"])
    assert runner._cached_differs(cached, cfg, 8) == ""
    relative = cfg.model_copy(update={"testbed": os.path.relpath(cfg.testbed)})  # `--out` spelt another way
    assert relative.testbed != cfg.testbed and runner._cached_differs(cached, relative, 8) == ""
    assert runner._cached_differs(cached, cfg, 9) == "8 episodes, not 9"
    count = cfg.model_copy(update={"reward": cfg.reward.model_copy(update={"over_sensing": "count"})})
    assert runner._cached_differs(cached, count, 8) == "trained on another scenario configuration"
    assert runner._cached_differs(tmp_path / "none.npz", cfg, 8) == "none"
