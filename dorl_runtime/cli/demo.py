"""`dorl demo`: the main job — DO-RL against EPOS, MAPPO and Greedy on the shipped dense testbed."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dorl_runtime.cli.errors import UserError
from dorl_runtime.cli.experiment import policy_files
from dorl_runtime.methods.catalog import COMPARED, LEARNING_METHODS
from dorl_runtime.cli.config_options import add_config_options, config_from_args

if TYPE_CHECKING:
    from dorl_runtime.config import ScenarioConfig
    from dorl_runtime.experiments.results import StudyResult


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="DO-RL vs EPOS, MAPPO and Greedy on the shipped dense testbed: table and figures.",
        options=_add_options,
    )
    p.set_defaults(func=run)


def _add_options(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Loads the shipped dense testbed (no simulation needed), evaluates DO-RL and MAPPO "
        "from the policies shipped with the package (trained by `dorl train`), EPOS and Greedy on the "
        "evaluation split, prints the SPEC §2 metrics (mean ± std over seeds) and writes the figures "
        "(metrics, trajectories of the first periods, battery left per period, energy per charging "
        "station) to --out. --train trains DO-RL and MAPPO from scratch first (a short budget)."
    )
    p.add_argument("--drones", type=int, default=None, help="Drones U (default 16).")
    p.add_argument("--periods", type=int, default=None, help="Periods T (default 8).")
    p.add_argument("--testbed", default=None, help="dense, sparse or an .npz path (default dense).")
    p.add_argument("--seed", type=int, default=None, help="First seed (default 0).")
    p.add_argument("--seeds", type=int, default=3, metavar="K", help="Episodes, seeds S..S+K-1 (default 3).")
    p.add_argument("--out", default="out/demo", metavar="DIR", help="Figures and CSV (default out/demo).")
    p.add_argument("--train", action="store_true",
                   help="Train DO-RL and MAPPO from scratch here instead of using the shipped policies.")
    p.add_argument("--train-episodes", default="200,16", metavar="N[,M]",
                   help="With --train: do-rl[,mappo] training episodes (default 200,16).")
    p.add_argument("--policy", action="append", default=[], metavar="METHOD=FILE",
                   help="Use this policy .npz (or `dorl train` run folder) for do-rl or mappo instead of the "
                   "shipped one (repeatable).")
    p.add_argument("--methods", default=",".join(COMPARED), help="Comma-separated methods (default all four).")
    p.add_argument("--no-figures", action="store_true", help="Skip the figures (CSV and table only).")
    p.add_argument("--json", action="store_true", help="Print one JSON object instead of a table.")
    add_config_options(p)


def run(args: argparse.Namespace) -> int:
    # the testbed files, the world and the policies load numpy (~0.15 s) and more: paid by a run, not by --help
    from dorl_runtime.policy.numpy_policy import PolicyFileError
    from dorl_runtime.env.traffic.testbed import TestbedError, load_testbed
    from dorl_runtime.env.world import WorldError
    from dorl_runtime.methods.selectors import SelectorUnavailable

    cfg, methods, budget, policies = _options(args)
    out = Path(args.out)
    try:
        values = load_testbed(cfg.testbed).values
        if args.train:
            policies |= _train_from_scratch(cfg, values, methods, budget, out)
        res = _evaluate(cfg, methods, args.seeds, policies, out)
    except (TestbedError, WorldError, PolicyFileError, SelectorUnavailable) as err:
        raise UserError(str(err)) from None
    figs = _write_files(res, out, policies, train=args.train, draw=not args.no_figures)
    if args.json:
        _print_json(cfg, args.seeds, res, figs)
    else:
        _print_table(cfg, args.seeds, res, figs, out)
    return 0


def _options(args: argparse.Namespace) -> tuple[ScenarioConfig, tuple[str, ...], dict[str, int], dict[str, Path]]:
    """The scenario, the methods, the training budget per learning method and the given policies."""
    cfg = config_from_args(args, drones=args.drones, periods=args.periods, testbed=args.testbed, seed=args.seed)
    if args.seeds < 1:
        raise UserError(f"--seeds {args.seeds}: need at least 1 seed")
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    bad = [m for m in methods if m not in COMPARED]
    if bad:
        raise UserError(f"--methods: unknown {', '.join(bad)}; choose from {', '.join(COMPARED)}")
    try:
        budget = [int(x) for x in args.train_episodes.split(",")]
    except ValueError:
        raise UserError(f"--train-episodes {args.train_episodes!r}: need N or N,M (integers)") from None
    return cfg, methods, {"do-rl": budget[0], "mappo": budget[-1]}, policy_files(args.policy)


def _train_from_scratch(cfg: ScenarioConfig, values, methods: tuple[str, ...], budget: dict[str, int],
                        out: Path) -> dict[str, Path]:
    """--train: a policy per learning method, trained here into OUT/train-METHOD."""
    # the study runner (every method, numpy, the world model): ~0.6 s of import, paid by a run, not by --help
    from dorl_runtime.experiments.runner import train_policy
    from dorl_runtime.logs import get_logger

    log = get_logger("demo")
    trained: dict[str, Path] = {}
    for m in (m for m in methods if m in LEARNING_METHODS):
        run_dir = out / f"train-{m}"
        if (run_dir / "train.csv").exists():
            raise UserError(f"{run_dir} already holds a run; remove it or choose another --out")
        log.info("training from scratch", method=m, episodes=budget[m], out=str(run_dir))
        info = train_policy(m, cfg, values, run_dir, budget[m])
        log.info("trained", **info)
        trained[m] = run_dir / "policy.npz"
    return trained


def _evaluate(cfg: ScenarioConfig, methods: tuple[str, ...], seeds: int, policies: dict[str, Path],
              out: Path) -> StudyResult:
    """Every method on the scenario as a one-point study (its rows, summary and p-values)."""
    # the study runner (every method, numpy, the world model): ~0.6 s of import, paid by a run, not by --help
    from dorl_runtime.experiments.runner import Settings, run_study
    from dorl_runtime.experiments.studies import Point, Study
    from dorl_runtime.logs import get_logger

    label = Path(cfg.testbed).stem
    study = Study("demo", "testbed", f"dorl demo: {cfg.drones} drones, {cfg.periods} periods, {label} testbed",
                  lambda quick: [Point(label, label, cfg=cfg)], "")
    st = Settings(out=out, seeds=seeds, methods=methods, first_seed=cfg.seed, train_missing=False)
    get_logger("demo").info("evaluating", methods=",".join(methods), seeds=seeds, drones=cfg.drones,
                            periods=cfg.periods)
    return run_study(study, st, checkpoints=policies)


def _write_files(res: StudyResult, out: Path, policies: dict[str, Path], train: bool, draw: bool) -> list[Path]:
    """demo.csv, demo_summary.csv, demo_pvalues.csv and, when drawn, the figures (after --train
    the training curves too); returns the figures."""
    # the figures and results modules load numpy (~0.15 s): paid by a run, not by --help
    from dorl_runtime.experiments import figures
    from dorl_runtime.experiments.results import write_csv

    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "demo.csv", res.rows)
    write_csv(out / "demo_summary.csv", res.summary)
    if res.pvalues:
        write_csv(out / "demo_pvalues.csv", res.pvalues)
    figs = figures.study_figures(res, out) if draw else []
    for m, path in policies.items():
        if train and draw:
            f = figures.training_figure(path.parent, out / f"training-{m}.png")
            if f:
                figs.append(f)
    return figs


def _means(res: StudyResult) -> tuple[dict[str, dict[str, float]], dict[str, dict[str, float]], dict[str, str]]:
    """Per method: every metric's mean, its std, and (learning methods) the policy flown."""
    # the metrics module loads numpy (~0.15 s): paid by a run, not by --help
    from dorl_runtime.env.metrics import METRIC_NAMES

    rows = {s["method"]: {m: s[f"{m}_mean"] for m in METRIC_NAMES} for s in res.summary}
    std = {s["method"]: {m: s[f"{m}_std"] for m in METRIC_NAMES} for s in res.summary}
    policies = {s["method"]: s["policy"] for s in res.summary if s["method"] in LEARNING_METHODS}
    return rows, std, policies


def _print_json(cfg: ScenarioConfig, seeds: int, res: StudyResult, figs: list[Path]) -> None:
    rows, std, policies = _means(res)
    report: dict[str, Any] = {"testbed": cfg.testbed, "drones": cfg.drones, "periods": cfg.periods, "seed": cfg.seed,
                              "seeds": seeds, "methods": rows, "std": std, "policies": policies,
                              "notes": res.notes, "figures": [str(f) for f in figs]}
    print(json.dumps(report, indent=2))


def _print_table(cfg: ScenarioConfig, seeds: int, res: StudyResult, figs: list[Path], out: Path) -> None:
    # rich's console and table (~0.1 s) and the metrics module (numpy): paid when the table is printed
    from rich.console import Console
    from rich.table import Table
    from dorl_runtime.env.metrics import METRIC_NAMES

    rows, std, policies = _means(res)
    table = Table(title=f"{cfg.testbed} testbed, {cfg.drones} drones, {cfg.periods} periods (eval split), "
                        f"seeds {cfg.seed}..{cfg.seed + seeds - 1}: mean ± std")
    table.add_column("method")
    for m in METRIC_NAMES:
        table.add_column(m, justify="right")
    for name, vals in rows.items():
        table.add_row(name, *(f"{vals[m]:.3f}±{std[name][m]:.3f}" for m in METRIC_NAMES))
    con = Console()
    if not con.is_terminal:  # piped: wide enough for mean ± std in every column
        con = Console(width=170)
    con.print(table)
    pv = {p["baseline"]: p for p in res.pvalues if p["metric"] == "overall"}
    for b, p in pv.items():
        rel = f" ({100 * p['relative']:+.1f} %)" if p["baseline_mean"] >= 0.1 else ""  # % of ~0 means nothing
        con.print(f"DO-RL − {b}: overall {p['mean'] - p['baseline_mean']:+.4f}{rel}; Mann-Whitney U p = "
                  f"{p['p_value']:.3g}, paired Wilcoxon p = {p['p_wilcoxon_paired']:.3g} ({p['n']} seeds)")
    for m, pol in policies.items():
        con.print(f"{m} policy: {pol}")
    for n in res.notes:
        con.print(f"note: {n}")
    if figs:
        con.print(f"figures in {out}: " + ", ".join(f.name for f in figs))
