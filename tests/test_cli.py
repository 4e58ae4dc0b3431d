"""Smoke tests: each CLI entry point in a real subprocess, tiny sizes."""

import json
import subprocess
import sys

import pytest
from cli_helpers import dorl


def test_help_lists_commands():
    out = dorl("--help").stdout
    for cmd in ("demo", "traffic", "config"):
        assert cmd in out


def test_config_show_and_check(tmp_path):
    assert "plans.reserve" in dorl("config", "show").stdout
    cfg = tmp_path / "c.yaml"
    cfg.write_text("drones: 9\n")
    data = json.loads(dorl("config", "check", "--config", str(cfg), "--set", "periods=4").stdout)
    assert data["drones"] == 9 and data["periods"] == 4


def test_bad_config_value_is_one_clear_line():
    proc = dorl("config", "check", "--set", "stations=7", check=False)
    assert proc.returncode == 2
    assert "stations=7" in proc.stderr and "perfect square" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_demo_json_runs_greedy_on_the_shipped_testbed():
    proc = dorl("--log-json", "demo", "--drones", "4", "--periods", "2", "--json")
    data = json.loads(proc.stdout)
    assert data["drones"] == 4 and data["testbed"] == "dense"
    g = data["methods"]["greedy"]
    assert 0 < g["efficiency"] and 0 < g["energy"] <= 0.75
    # --log-json: every log line on stderr is a JSON object
    lines = [l for l in proc.stderr.splitlines() if l.strip()]
    assert lines and all(json.loads(l)["event"] for l in lines)


def test_demo_refuses_a_missing_testbed(tmp_path):
    proc = dorl("demo", "--testbed", str(tmp_path / "nope.npz"), check=False)
    assert proc.returncode == 2
    assert "nope.npz" in proc.stderr and "Traceback" not in proc.stderr


def test_grid_build_refuses_a_geometry_it_cannot_honour():
    proc = dorl("traffic", "build", "--source", "grid", "--cell", "160", "--periods", "1", check=False)
    assert proc.returncode == 2
    assert "--cell" in proc.stderr and "--keep-dir" in proc.stderr and "Traceback" not in proc.stderr


# What a `--help` may import: the parser is built from argparse and the light modules that hold the
# names it prints (methods/catalog.py, epos/cost_names.py, the agent's help line in agent/__init__.py),
# and a command's options load only what they name (the agent options: agent/zconf.py and Zenoh).
# benchmarks/bench_cli.py measures the start-up; this keeps the imports from creeping back.
HEAVY = {"torch", "zenoh", "numpy", "scipy", "pydantic", "structlog", "rich", "yaml", "matplotlib", "asyncio",
         "libsumo", "tensorboard"}
NAME_MODULES = ("dorl_runtime.methods.catalog", "dorl_runtime.epos.cost_names")
NAME_PACKAGES = {"dorl_runtime.methods", "dorl_runtime.epos", "dorl_runtime.agent"}  # their __init__ only
ZENOH_COMMANDS = {"router", "agent", "swarm"}  # their options come from agent/options.py (Zenoh, ~35 ms)
HELP_COMMANDS = ["", "demo", "traffic", "traffic build", "traffic info", "config", "epos", "epos run", "router",
                 "agent", "swarm", "swarm up", "swarm run", "train", "evaluate", "experiment"]
_IMPORTS_AFTER_HELP = (
    "import json, sys\n"
    "from dorl_runtime.cli.main import main\n"
    "try:\n"
    "    main(sys.argv[1:])\n"
    "except SystemExit as e:\n"
    "    assert e.code == 0, e.code\n"
    "print(json.dumps(sorted(sys.modules)))\n"
)


def _modules_after(*argv: str) -> tuple[str, set[str]]:
    proc = subprocess.run([sys.executable, "-c", _IMPORTS_AFTER_HELP, *argv], capture_output=True, text=True,
                          timeout=60, check=True)
    out, _, modules = proc.stdout.rstrip().rpartition("\n")
    return out, set(json.loads(modules))


def test_dorl_help_imports_no_subsystem():
    out, modules = _modules_after("--help")
    assert "usage: dorl" in out and "experiment" in out
    assert not {m.split(".")[0] for m in modules} & HEAVY
    ours = {m for m in modules if m.startswith("dorl_runtime.")} - NAME_PACKAGES
    # the command modules and the names, nothing of the world, EPOS, agents, learner, methods, swarm or config
    assert all(m.startswith(("dorl_runtime.cli",) + NAME_MODULES) for m in ours), sorted(ours)


@pytest.mark.parametrize("command", HELP_COMMANDS[1:])
def test_a_command_help_imports_only_what_its_options_need(command):
    out, modules = _modules_after(*command.split(), "--help")
    assert out.startswith(f"usage: dorl {command} ")
    allowed = {"zenoh"} if command.split()[0] in ZENOH_COMMANDS else set()
    assert not {m.split(".")[0] for m in modules} & (HEAVY - allowed)
    # of the package: the command modules, the studies' table, the agent options (and their packages)
    ours = {m for m in modules if m.startswith("dorl_runtime.")} - NAME_PACKAGES - {"dorl_runtime.experiments"}
    allowed_ours = ("dorl_runtime.cli", "dorl_runtime.experiments.studies", "dorl_runtime.agent.options",
                    "dorl_runtime.agent.zconf") + NAME_MODULES
    assert all(m.startswith(allowed_ours) for m in ours), sorted(ours)


def test_the_catalog_names_what_the_registry_runs():
    """The help lists methods from methods/catalog.py; the registry attaches their entry points."""
    from dorl_runtime.methods.catalog import LEARNING_METHODS, METHOD_DESCRIPTIONS
    from dorl_runtime.methods.registry import METHODS

    assert list(METHODS) == list(METHOD_DESCRIPTIONS)  # the order the help lists them in
    assert LEARNING_METHODS == tuple(name for name, m in METHODS.items() if m.learns)


def test_deferred_options_parse_as_before():
    """A sub-command's options are added when it is parsed: nested actions and defaults included."""
    from dorl_runtime.cli.main import build_parser

    args = build_parser().parse_args(["epos", "run", "--dataset", "d", "--alpha", "0.1,0.2"])
    assert (args.command, args.epos_command, args.dataset) == ("epos", "run", "d")
    assert args.alpha == (0.1, 0.2) and args.engine == "fast"
    assert callable(args.func)
    args = build_parser().parse_args(["--log-json", "demo", "--seeds", "2"])
    assert args.log_json and args.seeds == 2 and args.methods == "do-rl,epos,mappo,greedy" and callable(args.func)


_ENTRY_AFTER_TORCH = (
    "import atexit, sys\n"
    "import torch\n"
    "atexit.register(lambda: print('exit handlers ran', flush=True))\n"
    "sys.argv = ['dorl', *sys.argv[1:]]\n"
    "from dorl_runtime.cli.main import entry\n"
    "entry()\n"
)


@pytest.mark.parametrize(("args", "status"), [(["config", "check", "--set", "periods=4"], 0),
                                               (["config", "check", "--set", "stations=7"], 2)])
def test_a_process_that_imported_torch_runs_its_exit_handlers_and_keeps_its_status(args, status):
    # GIVEN a `dorl` process that imported torch (it leaves without the interpreter's teardown)
    proc = subprocess.run([sys.executable, "-c", _ENTRY_AFTER_TORCH, *args], capture_output=True, text=True,
                          timeout=120)
    # THEN its exit handlers ran, what it printed came out, and its exit status is the command's
    assert proc.returncode == status, proc.stderr
    assert proc.stdout.rstrip().endswith("exit handlers ran")
    if status == 0:
        assert json.loads(proc.stdout.rsplit("exit handlers ran", 1)[0])["periods"] == 4
    else:
        assert "stations=7" in proc.stderr
