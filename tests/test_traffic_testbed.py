"""Testbed files (save/load/info, bad files) and the daily profile with tiling; no SUMO runs here."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from dorl_runtime.env.traffic.daily import HOURLY, demand_factor, parse_clock, tile_minutes
from dorl_runtime.env.traffic.testbed import (
    Testbed,
    TestbedError,
    load_testbed,
    save_testbed,
    testbed_info,
)
from dorl_runtime.env.traffic.window import Window


def _tb(periods=3, rows=2, cols=3, seed=0) -> Testbed:
    rng = np.random.default_rng(seed)
    v = rng.integers(0, 9, size=(periods, rows * cols, 30))
    e = rng.integers(0, 5, size=periods * 30)
    return Testbed(values=v, rows=rows, cols=cols, cell_m=200.0, provenance={"source": "unit", "seed": seed},
                   entries=e)


def test_save_load_round_trip(tmp_path):
    tb = _tb()
    path = tmp_path / "sub" / "t.npz"
    save_testbed(path, tb)
    back = load_testbed(str(path))
    assert np.array_equal(back.values, tb.values)
    assert np.array_equal(back.entries, tb.entries)
    assert (back.rows, back.cols, back.cell_m) == (2, 3, 200.0)
    assert back.provenance == tb.provenance
    assert (back.periods, back.cells, back.slots) == (3, 6, 30)
    assert back.values.dtype == np.int64 and not back.values.flags.writeable
    assert [p.name for p in path.parent.iterdir()] == ["t.npz"]  # no temp file left behind


def test_hand_made_testbed_without_entries(tmp_path):
    tb = Testbed(values=np.ones((2, 4, 30), dtype=np.int32), rows=2, cols=2, cell_m=100.0)
    save_testbed(tmp_path / "hand.npz", tb)
    back = load_testbed(tmp_path / "hand.npz")
    assert back.values.sum() == 240 and back.entries.size == 0
    assert testbed_info(back)["vehicles_per_hour"] is None


def test_save_refuses_counts_beyond_uint16(tmp_path):
    v = np.zeros((1, 1, 30), dtype=np.int64)
    v[0, 0, 0] = 70_000
    with pytest.raises(TestbedError, match="uint16"):
        save_testbed(tmp_path / "big.npz", Testbed(values=v, rows=1, cols=1, cell_m=200.0, entries=np.zeros(30)))


def test_info_fields():
    tb = _tb(periods=4)
    info = testbed_info(tb)
    assert info["shape"] == [4, 6, 30]
    assert info["total"] == int(tb.values.sum())
    assert info["per_period"] == [int(x) for x in tb.values.sum(axis=(1, 2))]
    per_cell = tb.values.sum(axis=(0, 2))
    b = info["busiest_cell"]
    assert b["index"] == int(per_cell.argmax()) and b["total"] == int(per_cell.max())
    assert (b["row"], b["col"]) == divmod(b["index"], 3)
    assert info["vehicles_per_hour"] == pytest.approx(tb.entries.sum() * 60 / 120, abs=0.05)
    assert info["provenance"] == {"source": "unit", "seed": 0}
    json.dumps(info)  # serialisable as is


def test_missing_file_names_it(tmp_path):
    with pytest.raises(TestbedError, match="nope.npz.*no such file"):
        load_testbed(str(tmp_path / "nope.npz"))


def test_corrupt_file_names_it(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 this is not a zip archive at all")
    with pytest.raises(TestbedError, match="bad.npz.*cannot read"):
        load_testbed(bad)
    trunc = tmp_path / "trunc.npz"
    save_testbed(trunc, _tb())
    trunc.write_bytes(trunc.read_bytes()[:200])
    with pytest.raises(TestbedError, match="trunc.npz"):
        load_testbed(trunc)


def test_foreign_npz_and_wrong_shapes(tmp_path):
    other = tmp_path / "other.npz"
    np.savez(other, a=np.zeros(3))
    with pytest.raises(TestbedError, match="other.npz.*missing arrays"):
        load_testbed(other)
    good = _tb()
    for name, values in (("flat", np.zeros((3, 180), dtype=np.uint16)),
                         ("slots", np.zeros((3, 6, 29), dtype=np.uint16)),
                         ("cells", np.zeros((3, 5, 30), dtype=np.uint16))):
        p = tmp_path / f"{name}.npz"
        np.savez(p, values=values, entries=np.zeros(90, dtype=np.int32), grid=np.array([2, 3]),
                 cell_m=np.float64(200), provenance=np.array(json.dumps(good.provenance)))
        with pytest.raises(TestbedError, match=f"{name}.npz.*shape"):
            load_testbed(p)


def test_bad_provenance_json(tmp_path):
    p = tmp_path / "prov.npz"
    np.savez(p, values=np.zeros((1, 1, 30), dtype=np.uint16), entries=np.zeros(30, dtype=np.int32),
             grid=np.array([1, 1]), cell_m=np.float64(200), provenance=np.array("{not json"))
    with pytest.raises(TestbedError, match="prov.npz.*JSON"):
        load_testbed(p)


def test_a_zip_that_is_no_npz(tmp_path):
    p = tmp_path / "zip.npz"
    with zipfile.ZipFile(p, "w") as z:
        z.writestr("values.npy", b"garbage")
    with pytest.raises(TestbedError, match="zip.npz"):
        load_testbed(p)


def test_window_cells_row_zero_is_north():
    w = Window(100.0, 1000.0, 600.0, 400.0, 200.0)  # 2 rows × 3 cols, y from 1000 (south) to 1400
    assert (w.rows, w.cols) == (2, 3)
    pts = np.array([[150, 1390], [450, 1390], [699, 1001], [100, 1000], [99, 1200], [300, 1400], [300, 1399.9]])
    # half-open: the west and north borders belong to the window, the east and south ones do not
    assert w.cell_of(pts).tolist() == [0, 1, 5, -1, -1, 1, 1]
    with pytest.raises(TestbedError, match="multiple"):
        Window(0, 0, 500, 400, 200)


# --- daily profile and tiling -------------------------------------------------------------


def test_daily_profile_shape():
    assert HOURLY.mean() == pytest.approx(1.0)
    assert HOURLY[3] < 0.2 < 1.5 < HOURLY[8] and HOURLY[17] > 1.5  # quiet night, two peaks
    # piecewise linear between hour midpoints, periodic over a day
    assert demand_factor(8.5 * 3600) == pytest.approx(HOURLY[8])
    assert demand_factor(9.0 * 3600) == pytest.approx((HOURLY[8] + HOURLY[9]) / 2)
    assert demand_factor(8.5 * 3600 + 86400) == pytest.approx(HOURLY[8])
    assert parse_clock("08:30") == 30600
    with pytest.raises(ValueError, match="HH:MM"):
        parse_clock("8h")


def test_tiling_keeps_the_simulation_and_scales_by_time_of_day():
    M, N = 60, 4
    counts = np.full((M, N), 200, dtype=np.int64)
    entries = np.full(M, 50, dtype=np.int64)
    clock0 = 8 * 3600  # the simulated hour is 08:00–09:00
    out, out_e, info = tile_minutes(counts, entries, 24 * 60, clock0, seed=3)
    assert out.shape == (24 * 60, N) and out_e.shape == (24 * 60,)
    assert np.array_equal(out[:M], counts) and np.array_equal(out_e[:M], entries)
    assert info["simulated_minutes"] == M and info["tiled_minutes"] == 24 * 60
    # 03:00–04:00 is 19 hours after 08:00: thinned to about HOURLY[3]/HOURLY[8] of the counts
    night = out[19 * 60:20 * 60].mean()
    f = (demand_factor(clock0 + 60.0 * np.arange(19 * 60, 20 * 60)) / demand_factor(clock0 + 60.0 * np.arange(60))).mean()
    assert night == pytest.approx(200 * f, rel=0.05)
    assert night < 30
    # the evening peak 17:00–18:00 is busier than 08:00 (factor > 1)
    assert out[9 * 60:10 * 60].mean() > 200
    again, _, _ = tile_minutes(counts, entries, 24 * 60, clock0, seed=3)
    other, _, _ = tile_minutes(counts, entries, 24 * 60, clock0, seed=4)
    assert np.array_equal(again, out) and not np.array_equal(other, out)
