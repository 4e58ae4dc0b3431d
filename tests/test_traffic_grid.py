"""The embedded grid city: shipped testbeds, bit-for-bit prefix rebuilds, determinism, full rebuilds (slow)."""

from __future__ import annotations

import json
import numpy as np
import pytest

from dorl_runtime.cli.main import main
from dorl_runtime.logs import configure_logging
from dorl_runtime.env.traffic import gridcity
from dorl_runtime.env.traffic.build import build_grid
from dorl_runtime.env.traffic.testbed import load_testbed, resolve_testbed_path, testbed_info


@pytest.fixture(autouse=True)
def _logs_to_the_session_stderr():
    """`main()` points structlog at the stderr of the moment, capsys's in CLI tests, closed after
    the test; log to the session's stderr again so that later tests' log lines have somewhere to go."""
    yield
    configure_logging()


@pytest.fixture(scope="module")
def shipped():
    return {name: load_testbed(name) for name in ("dense", "sparse")}


def test_shipped_testbeds_are_complete(shipped):
    for name, tb in shipped.items():
        assert tb.values.shape == (100, 64, 30), name
        assert (tb.rows, tb.cols, tb.cell_m) == (8, 8, 200.0)
        prov = tb.provenance
        assert prov["source"] == "grid" and prov["variant"] == name and not prov["tiled"]
        assert prov["command"].startswith(f"dorl traffic build --source grid --variant {name}")
        assert prov["sumo_version"].startswith("SUMO 1.28")
        assert resolve_testbed_path(name).stat().st_size < 5 * 1024 * 1024


def test_shipped_demand_levels_and_daily_cycle(shipped):
    dense, sparse = testbed_info(shipped["dense"]), testbed_info(shipped["sparse"])
    assert 1700 <= dense["vehicles_per_hour"] <= 2400  # "about 2 000 vehicles an hour" (the paper's map)
    assert 150 <= sparse["vehicles_per_hour"] <= 600  # "a few hundred"
    for tb in shipped.values():
        pp = np.array(testbed_info(tb)["per_period"])
        night = pp[4:10].mean()  # 02:00–05:00 of day 0
        morning = pp[15:19].mean()  # 07:30–09:30
        evening = pp[33:37].mean()  # 16:30–18:30
        assert morning > 4 * night and evening > 4 * night


def test_hotspots_move_during_the_day_and_recur_the_next_day(shipped):
    """Where the traffic is changes with the time of day (gridcity.PHASES), the same way on both days."""
    v = shipped["dense"].values

    def share(periods: slice, rows, cols) -> float:
        per_cell = v[periods].sum(axis=(0, 2))
        return per_cell[[r * 8 + c for r in rows for c in cols]].sum() / per_cell.sum()

    shops_sw, business_ne, housing_nw = ((6, 7), (0, 1)), ((0, 1), (6, 7)), ((0, 1), (0, 1))
    for day in (0, 1):
        at = lambda h: slice(48 * day + 2 * h, 48 * day + 2 * h + 2)  # noqa: E731  (the hour h:00–h+1:00)
        assert share(at(12), *shops_sw) > 2.5 * share(at(8), *shops_sw)  # shopping at midday
        assert share(at(8), *business_ne) > 3 * share(at(21), *business_ne)  # offices: busy in the morning
        assert share(at(8), *housing_nw) > 2 * share(at(12), *housing_nw)  # commuters leave home


def test_sparse_concentrates_on_fewer_roads(shipped):
    def top_share(tb):
        per_cell = np.sort(tb.values.sum(axis=(0, 2)))[::-1]
        return per_cell[:28].sum() / per_cell.sum()  # the 28 cells of the four inner arterials

    assert top_share(shipped["sparse"]) > top_share(shipped["dense"])
    assert top_share(shipped["sparse"]) > 0.9


@pytest.mark.parametrize("variant", ["dense", "sparse"])
def test_short_rebuild_is_the_shipped_prefix(shipped, variant):
    tb = build_grid(variant, periods=2, progress=False)
    assert np.array_equal(tb.values, shipped[variant].values[:2])
    assert np.array_equal(tb.entries, shipped[variant].entries[:60])


def test_prefix_property_under_peak_load():
    """A build is causal: 1 period from 17:00 equals the first period of 2 periods from 17:00."""
    two = build_grid("dense", periods=2, start_hour=17, warmup_min=3, progress=False)
    one = build_grid("dense", periods=1, start_hour=17, warmup_min=3, progress=False)
    assert np.array_equal(one.values, two.values[:1])
    assert np.array_equal(one.entries, two.entries[:30])
    assert one.values.sum() > 5000  # a real evening peak, not an empty network


def test_demand_hours_do_not_depend_on_build_length(tmp_path):
    edges = gridcity.read_edges(gridcity.build_network(tmp_path))
    a, b = gridcity.Demand(edges, gridcity.VARIANTS["dense"], 7), gridcity.Demand(edges, gridcity.VARIANTS["dense"], 7)
    h8 = b.hour(8)
    for k in range(8):
        a.hour(k)  # drawing other hours first changes nothing
    for key, arr in a.hour(8).items():
        assert np.array_equal(arr, h8[key]), key
    other = gridcity.Demand(edges, gridcity.VARIANTS["dense"], 8).hour(8)  # another seed, other trips
    assert len(other["depart"]) != len(h8["depart"]) or not np.array_equal(other["from"], h8["from"])
    s = gridcity.Demand(edges, gridcity.VARIANTS["sparse"], 7).hour(8)
    assert np.all(edges.arterial[s["from"]]) and np.all(edges.arterial[s["to"]])


def test_cli_info_on_shipped(capsys):
    assert main(["traffic", "info", "dense", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["shape"] == [100, 64, 30]
    assert set(info) >= {"shape", "provenance", "vehicles_per_hour", "total", "per_period", "busiest_cell"}
    assert len(info["per_period"]) == 100 and sum(info["per_period"]) == info["total"]
    assert main(["traffic", "info", "sparse"]) == 0
    assert "rebuild        dorl traffic build --source grid --variant sparse" in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.timeout(1800)
@pytest.mark.parametrize("variant", ["dense", "sparse"])
def test_full_rebuild_bit_for_bit(shipped, variant):
    tb = build_grid(variant, periods=100, progress=False)
    assert np.array_equal(tb.values, shipped[variant].values)
    assert np.array_equal(tb.entries, shipped[variant].entries)
