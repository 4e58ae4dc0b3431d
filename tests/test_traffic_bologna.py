"""Real data: the Bologna 'joined' SUMO scenario (one morning hour, ~11 000 vehicles) builds a testbed.

The scenario lives in the shared data folder beside the repository (`../shared/data/sumo/...`);
where it is absent (a bare clone) the test is skipped. Only 5 warm-up + 20 counted minutes are
simulated to keep it short; the rest of the period is tiled, which the build reports.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dorl_runtime.env.traffic.build import build_scenario
from dorl_runtime.env.traffic.window import net_bounds

BOLOGNA = Path(__file__).resolve().parents[2] / "shared" / "data" / "sumo" / "bologna-joined"
CFG = BOLOGNA / "run.sumocfg"

pytestmark = pytest.mark.skipif(not CFG.is_file(), reason=f"Bologna scenario not found at {CFG} "
                                "(the shared data folder is not beside this repository)")


def test_bologna_builds_a_testbed():
    tb = build_scenario(str(CFG), warmup_min=5, periods=1, max_minutes=20, seed=1, progress=False)
    assert tb.values.shape == (1, 64, 30)
    prov = tb.provenance
    xmin, ymin, xmax, ymax = net_bounds(BOLOGNA / "joined_buslanes.net.xml")
    ox, oy = prov["window"]["origin"]
    assert ox == pytest.approx((xmin + xmax - 1600) / 2) and oy == pytest.approx((ymin + ymax - 1600) / 2)
    assert prov["tiled"] and prov["tiling"]["simulated_minutes"] == 20
    assert prov["vehicles_departed"] > 2000  # a few thousand in 25 minutes of the ~11 000 an hour
    sim = tb.values[0, :, :20]
    assert sim.sum() > 20_000 and (sim.sum(axis=1) > 0).sum() >= 48  # traffic in most cells
    assert tb.entries[:20].sum() * 3 > 3000  # thousands of vehicles an hour enter the window
    assert np.all(tb.values[0, :, 20:] <= 2 * tb.values[0, :, :10])  # tiled minutes scale minutes 0–9
