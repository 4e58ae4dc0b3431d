"""Counting on a hand-made road whose vehicles' cells and minutes are known, user scenarios, errors.

The road: netgenerate's 2×2 grid with 1000 m × 200 m blocks. The window is the whole network
(x 0..1000, y 0..200, one row of five 200 m cells). The northern street's eastbound lane runs at
y = 198.4 and the southern street's westbound lane at y = 1.6, both inside the window; the
southern eastbound lane (y = −1.6) is outside. Vehicles of type `exact` drive at exactly 10 m/s
(no dawdling, no speed spread), so a vehicle spends 20 s in each cell.
"""

from __future__ import annotations

import gzip
import json
import re
import shlex
import subprocess

import numpy as np
import pytest
from cli_helpers import dorl

from dorl_runtime.cli.main import main
from dorl_runtime.logs import configure_logging
from dorl_runtime.env.traffic.build import build_scenario
from dorl_runtime.env.traffic.counting import count_vehicles
from dorl_runtime.env.traffic.testbed import TestbedError, load_testbed
from dorl_runtime.env.traffic.tools import run_tool
from dorl_runtime.env.traffic.window import net_bounds, window_in_net
from dorl_runtime.swarm.children import dorl_command

ROUTES = """<routes>
  <vType id="exact" sigma="0" speedDev="0" maxSpeed="10" accel="100" decel="100" length="5"/>
  <vehicle id="a" type="exact" depart="5" departSpeed="max" departPos="0"><route edges="A1B1"/></vehicle>
  <vehicle id="c" type="exact" depart="15" departSpeed="max" departPos="0"><route edges="A1B1"/></vehicle>
  <vehicle id="b" type="exact" depart="30" departSpeed="max" departPos="0"><route edges="B0A0"/></vehicle>
  <vehicle id="d" type="exact" depart="30" departSpeed="max" departPos="0"><route edges="A0B0"/></vehicle>
</routes>
"""
# a: x = 3.2 + 10 (t − 6) eastbound, cells 0..4 during t ≈ 6–26, 26–46, 46–66, 66–86, 86–105
# c: the same 10 s later: 16–36, 36–56, 56–76, 76–96, 96–115
# b: x = 996.8 − 10 (t − 31) westbound, cells 4..0 during t ≈ 31–50, 50–70, 70–90, 90–110, 110–130
# d: on the southern eastbound lane, outside the window: never counted
EXPECTED = np.array([
    # cell 0  1  2  3  4
    [2, 2, 2, 1, 1],  # minute 0: a, c in cells 0–2; b in 4 and 3
    [1, 1, 3, 3, 2],  # minute 1: a in 2–4, c in 2–4, b in 3–0
    [1, 0, 0, 0, 0],  # minute 2: b in cell 0 until t = 130
    [0, 0, 0, 0, 0],
])


@pytest.fixture(autouse=True)
def _logs_to_the_session_stderr():
    """`main()` points structlog at the stderr of the moment, capsys's in CLI tests, closed after
    the test; log to the session's stderr again so that later tests' log lines have somewhere to go."""
    yield
    configure_logging()


@pytest.fixture(scope="module")
def road(tmp_path_factory):
    d = tmp_path_factory.mktemp("road")
    run_tool("netgenerate", ["--grid", "--grid.x-number", "2", "--grid.y-number", "2", "--grid.x-length", "1000",
                             "--grid.y-length", "200", "--no-turnarounds", "-o", "road.net.xml"], cwd=d)
    (d / "road.rou.xml").write_text(ROUTES)
    return d


def _count(road, **kw):
    w = window_in_net(road / "road.net.xml", (1000.0, 200.0), 200.0)
    kw.setdefault("warmup_s", 0.0)
    kw.setdefault("minutes", 4)
    return count_vehicles(["-n", str(road / "road.net.xml"), "-r", str(road / "road.rou.xml")], w,
                          label="road", progress=False, **kw)


def test_counts_distinct_vehicles_per_cell_minute(road):
    res = _count(road)
    assert res.counts.tolist() == EXPECTED.tolist()
    assert res.entries.tolist() == [3, 0, 0, 0]  # a, c, b enter in minute 0; d never does
    assert res.departed == 4 and res.minutes == 4 and not res.emptied
    assert res.last_departure_minute == 0


def test_warmup_shifts_the_minutes_and_finer_steps_agree(road):
    res = _count(road, warmup_s=60.0, minutes=3)
    assert res.counts.tolist() == EXPECTED[1:].tolist()
    assert res.entries.tolist() == [0, 0, 0]  # a, b and c entered during the warm-up
    half = _count(road, step_length=0.5)
    assert half.counts.tolist() == EXPECTED.tolist()


def test_stop_when_empty_returns_the_complete_minutes(road):
    res = _count(road, minutes=30, stop_when_empty=True)
    assert res.emptied
    assert 2 <= res.minutes < 30
    assert res.counts[:3].tolist() == EXPECTED[:3].tolist()


def test_short_scenario_is_tiled_and_says_so(road):
    tb = build_scenario(net=str(road / "road.net.xml"), routes=[str(road / "road.rou.xml")], size=(1000.0, 200.0),
                        warmup_min=0, periods=1, seed=5, clock="08:00", progress=False)
    assert tb.values.shape == (1, 5, 30)
    assert (tb.rows, tb.cols) == (1, 5)
    prov = tb.provenance
    assert prov["tiled"] and prov["scenario_emptied"]
    # the last departure is in minute 0, so the cycle is that one minute, repeated 30 times
    assert prov["tiling"]["simulated_minutes"] == 1 and prov["tiling"]["tiled_minutes"] == 30
    assert tb.values[0, :, 0].tolist() == EXPECTED[0].tolist()
    assert (tb.values[0] <= 2 * EXPECTED[0][:, None]).all()  # 08:00–08:30 factors stay within (0, 2)
    assert prov["window"]["origin"] == [0.0, 0.0] and prov["window"]["size"] == [1000.0, 200.0]
    assert prov["sumo_version"].startswith("SUMO")


def test_sumocfg_source_drops_outputs(road, tmp_path):
    cfg = road / "road.sumocfg"
    # an output the build must not write, and a log in the scenario's folder
    cfg.write_text("""<configuration>
  <input><net-file value="road.net.xml"/><route-files value="road.rou.xml"/></input>
  <output><tripinfo-output value="tripinfos.xml"/></output>
  <report><log value="sumo.log"/></report>
  <time><begin value="0"/><end value="50"/></time>
</configuration>""")
    tb = build_scenario(str(cfg), size=(1000.0, 200.0), warmup_min=0, periods=1, max_minutes=3, progress=False)
    assert tb.values[0, :, :3].T.tolist() == EXPECTED[:3].tolist()  # not cut at the cfg's end=50
    assert not (road / "tripinfos.xml").exists() and not (road / "sumo.log").exists()
    assert tb.provenance["tiled"] and tb.provenance["tiling"]["simulated_minutes"] == 3


# --- errors ---------------------------------------------------------------------------------


def test_window_outside_the_network(road):
    assert net_bounds(road / "road.net.xml") == (0.0, 0.0, 1000.0, 200.0)
    with pytest.raises(TestbedError, match=r"road.net.xml: window .* outside the network bounds"):
        build_scenario(net=str(road / "road.net.xml"), routes=[str(road / "road.rou.xml")], progress=False)
    with pytest.raises(TestbedError, match="outside"):
        build_scenario(net=str(road / "road.net.xml"), routes=[str(road / "road.rou.xml")], size=(400.0, 200.0),
                       origin=(800.0, 0.0), progress=False)


def test_missing_files_are_named(road, tmp_path):
    with pytest.raises(TestbedError, match="routes file .*missing.rou.xml does not exist"):
        build_scenario(net=str(road / "road.net.xml"), routes=[str(tmp_path / "missing.rou.xml")], progress=False)
    with pytest.raises(TestbedError, match="network file .*nonet.net.xml does not exist"):
        build_scenario(net=str(tmp_path / "nonet.net.xml"), routes=[str(road / "road.rou.xml")], progress=False)
    with pytest.raises(TestbedError, match="nocfg.sumocfg: no such file"):
        build_scenario(str(tmp_path / "nocfg.sumocfg"), progress=False)
    bad = tmp_path / "bad.sumocfg"
    bad.write_text("<configuration><input>")
    with pytest.raises(TestbedError, match="bad.sumocfg: not valid XML"):
        build_scenario(str(bad), progress=False)


def test_scenario_sumo_rejects(road, tmp_path):
    rou = tmp_path / "unknown-edge.rou.xml"
    rou.write_text('<routes><vehicle id="x" depart="0"><route edges="no_such_edge"/></vehicle></routes>')
    with pytest.raises(TestbedError, match=r"road.net.xml: SUMO rejected the scenario: .*no_such_edge"):
        build_scenario(net=str(road / "road.net.xml"), routes=[str(rou)], size=(1000.0, 200.0), progress=False)
    # truncated XML: SUMO itself segfaults on this one, the build must name the file instead
    net = tmp_path / "broken.net.xml"
    net.write_text('<net><location convBoundary="0,0,2000,2000"/><edge id="e" from="x"')
    with pytest.raises(TestbedError, match="broken.net.xml is not well-formed XML"):
        build_scenario(net=str(net), routes=[str(road / "road.rou.xml")], progress=False)
    # well-formed but not a network SUMO can use
    net2 = tmp_path / "empty.net.xml"
    net2.write_text('<net><location convBoundary="0,0,2000,2000"/><edge id="e" from="x" to="y"/></net>')
    with pytest.raises(TestbedError, match="empty.net.xml: SUMO rejected the scenario"):  # SUMO crashes here too
        build_scenario(net=str(net2), routes=[str(road / "road.rou.xml")], progress=False)
    # libsumo is usable again after a rejected scenario
    assert _count(road).counts.tolist() == EXPECTED.tolist()


# --- CLI --------------------------------------------------------------------------------------


def test_cli_build_and_info(road, tmp_path, capsys):
    out = tmp_path / "road.npz"
    rc = main(["traffic", "build", "--net", str(road / "road.net.xml"), "--routes", str(road / "road.rou.xml"),
               "--size", "1000,200", "--warmup", "0", "--periods", "1", "--seed", "2", "--out", str(out),
               "--no-progress"])
    assert rc == 0
    tb = load_testbed(out)
    assert tb.values.shape == (1, 5, 30) and tb.provenance["tiled"]
    capsys.readouterr()
    assert main(["traffic", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    for key in ("shape", "provenance", "vehicles_per_hour", "total", "per_period", "busiest_cell"):
        assert key in info
    assert info["shape"] == [1, 5, 30] and len(info["per_period"]) == 1
    assert main(["traffic", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "vehicles/hour" in text and "TILED" in text


@pytest.mark.parametrize("argv, needle", [
    (["traffic", "info", "/no/such/testbed.npz"], "/no/such/testbed.npz: no such file"),
    (["traffic", "build", "--net", "/no/such.net.xml", "--routes", "r.xml"], "/no/such.net.xml does not exist"),
    (["traffic", "build", "--source", "grid", "--variant", "dense", "--net", "x.net.xml"], "not --source grid"),
    (["traffic", "build", "--net", "x.net.xml", "--routes", "r.xml", "--origin", "1,2,3"], "--origin"),
])
def test_cli_errors_are_one_line_exit_2(argv, needle, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dorl: error:") and needle in err[0]
    assert "Traceback" not in err[0]


def test_cli_window_outside_exit_2(road, capsys):
    rc = main(["traffic", "build", "--net", str(road / "road.net.xml"), "--routes", str(road / "road.rou.xml"),
               "--origin=5000,5000", "--size", "200", "--no-progress"])
    assert rc == 2
    assert "outside the network bounds" in capsys.readouterr().err


# --- inputs checked before the city is generated or SUMO starts (real `dorl` processes) ------------


def _truncated_gz(src, dst):
    data = gzip.compress(src.read_bytes())
    dst.write_bytes(data[: len(data) // 2])
    return str(dst)


@pytest.mark.parametrize("case", ["net.gz", "rou.gz", "cell nan", "size inf", "warmup nan", "step 0.7", "step nan"])
def test_cli_build_refuses_bad_input_first(road, tmp_path, case):
    net, rou = str(road / "road.net.xml"), str(road / "road.rou.xml")
    base = ["--size", "1000,200", "--periods", "1", "--no-progress", "--out", str(tmp_path / "o.npz")]
    argv, words = {
        "net.gz": (["--net", _truncated_gz(road / "road.net.xml", tmp_path / "t.net.xml.gz"), "--routes", rou],
                   "t.net.xml.gz is truncated"),
        "rou.gz": (["--net", net, "--routes", _truncated_gz(road / "road.rou.xml", tmp_path / "t.rou.xml.gz")],
                   "t.rou.xml.gz is truncated"),
        "cell nan": (["--net", net, "--routes", rou, "--cell", "nan"], "--cell nan: must be a positive number"),
        "size inf": (["--net", net, "--routes", rou, "--size", "inf"], "--size 'inf': expected positive finite"),
        "warmup nan": (["--net", net, "--routes", rou, "--warmup", "nan"], "--warmup nan: must be a number"),
        "step 0.7": (["--net", net, "--routes", rou, "--step-length", "0.7"],
                     "--step-length 0.7: 60 s must be a whole number of steps"),
        "step nan": (["--source", "grid", "--step-length", "nan"], "--step-length nan: must be in (0, 1]"),
    }[case]
    res = dorl("traffic", "build", *([] if "grid" in argv else base), *argv, check=False, timeout=60)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and words in err[0], res.stderr
    assert not (tmp_path / "o.npz").exists(), "refused before anything was built"


def test_cli_rebuild_command_and_clock_from_the_scenario(road, tmp_path):
    # GIVEN a scenario that begins at 16:00, built from its own folder with relative paths and
    # a warm-up of one second (1/60 min: more digits than %g keeps)
    cfg = road / "late.sumocfg"
    cfg.write_text("""<configuration>
  <input><net-file value="road.net.xml"/><route-files value="road.rou.xml"/></input>
  <time><begin value="57600"/></time>
</configuration>""")
    rou = road / "late.rou.xml"  # the same vehicles, 16 hours later
    rou.write_text(re.sub(r'depart="(\d+)"', lambda m: f'depart="{57600 + int(m.group(1))}"', ROUTES))
    cfg.write_text(cfg.read_text().replace("road.rou.xml", "late.rou.xml"))
    out = tmp_path / "late.npz"
    warm = repr(1 / 60)
    res = subprocess.run(dorl_command("traffic", "build", "--source", "late.sumocfg", "--size", "1000,200",
                                      "--warmup", warm, "--periods", "1", "--max-minutes", "2", "--no-progress",
                                      "--out", str(out)), cwd=road, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    prov = load_testbed(out).provenance
    # THEN the clock is the scenario's begin (plus the warm-up), not 08:00
    assert prov["scenario_clock_at_begin"] == "16:00" and prov["start_clock"] == "16:00"
    # AND the recorded command rebuilds the same testbed from any folder
    cmd = prov["command"]
    assert f"--warmup={warm}" in cmd and f"--source={cfg.resolve()}" in cmd and "--clock" not in cmd
    again = tmp_path / "again.npz"
    argv = shlex.split(cmd)[3:] + ["--no-progress", "--out", str(again)]
    res = subprocess.run(dorl_command("traffic", "build", *argv), cwd=tmp_path, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert load_testbed(again).values.tolist() == load_testbed(out).values.tolist()


def test_cli_info_says_where_the_shipped_file_is():
    res = dorl("traffic", "info", "dense")
    first = res.stdout.splitlines()[0]
    assert first.startswith("testbed        dense (") and first.endswith("dense.npz)")
    assert json.loads(dorl("traffic", "info", "dense", "--json").stdout)["path"].endswith("dense.npz")


def test_cli_progress_bar_reaches_the_end(road, tmp_path):
    import os

    # rich draws the bar only on a terminal; FORCE_COLOR makes it draw into the captured stderr
    env = {**os.environ, "FORCE_COLOR": "1", "COLUMNS": "120"}
    res = subprocess.run(dorl_command("traffic", "build", "--net", str(road / "road.net.xml"), "--routes",
                                      str(road / "road.rou.xml"), "--size", "1000,200", "--periods", "1",
                                      "--warmup", "0", "--max-minutes", "2", "--out", str(tmp_path / "p.npz")),
                         env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    shown = re.findall(r"(\d+)/(\d+) sim", re.sub(r"\x1b\[[0-9;?]*[a-zA-Z]", "", res.stderr))
    assert shown and shown[-1] == ("2", "2"), shown
