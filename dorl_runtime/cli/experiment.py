"""`dorl experiment NAME`: one of the paper's studies (§6), CSV results, p-values and figures."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from dorl_runtime.cli.errors import UserError
from dorl_runtime.methods.catalog import COMPARED, LEARNING_METHODS, SELECTOR_NAMES


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "experiment",
        help="Run one of the paper's studies (density, periods, cells, stations, vehicles, fixed-density, overall).",
        options=_add_options,
    )
    p.set_defaults(func=run)


def _add_options(p: argparse.ArgumentParser) -> None:
    # the studies' table (its dataclasses, every study's points): ~15 ms that `dorl --help` need not pay
    from dorl_runtime.experiments.studies import STUDIES

    listed = "; ".join(f"{s.name}: {s.description}" for s in STUDIES.values())
    p.description = ("Evaluates DO-RL, EPOS, MAPPO and Greedy on the evaluation split for seeds 0..K-1 at each "
                     "value of the study's parameter and writes NAME.csv (per seed), NAME_summary.csv (mean, std), "
                     "NAME_pvalues.csv (Mann-Whitney U, DO-RL vs each baseline), NAME.md and PNG figures to --out. "
                     f"Studies: {listed}; 'all' runs every study.")
    p.add_argument("name", choices=[*STUDIES, "all"], metavar="NAME", help=f"{', '.join(STUDIES)} or all.")
    p.add_argument("--quick", action="store_true",
                   help="Small version (few seeds, small sizes, short training where needed): minutes.")
    p.add_argument("--out", default=None, metavar="DIR", help="Output folder (default out/experiments/NAME[-quick]).")
    p.add_argument("--seeds", type=int, default=None, metavar="K", help="Seeds per point (default 5; --quick 2).")
    p.add_argument("--methods", default=None, help="Comma-separated subset of do-rl,epos,mappo,greedy.")
    p.add_argument("--train-episodes", default=None, metavar="N[,M]",
                   help="Budget of a policy trained here when no shipped one fits: do-rl[,mappo] episodes "
                   "(default 400,80; --quick 16,8).")
    p.add_argument("--testbed-periods", type=int, default=None,
                   help="Periods of testbeds built here for other cell sizes (default 100; --quick 25).")
    p.add_argument("--policy", action="append", default=[], metavar="METHOD=FILE",
                   help="Use this policy .npz (or run folder) for do-rl or mappo instead of the shipped one, "
                   "at every point whose observations it reads (repeatable).")
    p.add_argument("--runs", default=None, metavar="DIR[,DIR]",
                   help="Also draw the training curves of these `dorl train` run folders.")
    p.add_argument("--selector", default="auto", choices=list(SELECTOR_NAMES),
                   help="Plan selector of DO-RL (auto is epos).")
    p.add_argument("--json", action="store_true", help="Print a JSON summary (files, notes) at the end.")


def policy_files(items: list[str]) -> dict[str, Path]:
    """--policy METHOD=FILE (a policy .npz or a `dorl train` run folder), by learning method."""
    files: dict[str, Path] = {}
    for item in items:
        meth, sep, path = item.partition("=")
        if not sep or meth not in LEARNING_METHODS:
            raise UserError(f"--policy {item!r}: need do-rl=FILE or mappo=FILE")
        p = Path(path)
        p = p / "policy.npz" if p.is_dir() else p
        if not p.is_file():
            raise UserError(f"--policy {item!r}: {p} is not a file")
        files[meth] = p
    return files


def run(args: argparse.Namespace) -> int:
    # the study runner (every method, numpy, the world model): ~0.6 s of import, paid by a run, not by --help
    from dorl_runtime.experiments import figures
    from dorl_runtime.experiments.results import markdown_table
    from dorl_runtime.experiments.runner import Settings, run_study, write_study
    from dorl_runtime.experiments.studies import STUDIES
    from dorl_runtime.logs import get_logger

    log = get_logger("experiment")
    seeds = args.seeds if args.seeds is not None else (2 if args.quick else 5)
    if seeds < 1:
        raise UserError(f"--seeds {seeds}: need at least 1 seed")
    methods = tuple(m.strip() for m in args.methods.split(",")) if args.methods else COMPARED
    bad = [m for m in methods if m not in COMPARED]
    if bad:
        raise UserError(f"--methods: unknown {', '.join(bad)}; choose from {', '.join(COMPARED)}")
    budget = {"do-rl": 16, "mappo": 8} if args.quick else {"do-rl": 400, "mappo": 80}
    if args.train_episodes:
        try:
            parts = [int(x) for x in args.train_episodes.split(",")]
        except ValueError:
            raise UserError(f"--train-episodes {args.train_episodes!r}: need N or N,M (integers)") from None
        budget["do-rl"] = parts[0]
        budget["mappo"] = parts[1] if len(parts) > 1 else parts[0]
    checkpoints = policy_files(args.policy)
    names = list(STUDIES) if args.name == "all" else [args.name]
    out = Path(args.out or f"out/experiments/{args.name}{'-quick' if args.quick else ''}")
    st = Settings(out=out, quick=args.quick, seeds=seeds, methods=methods, train_episodes=budget,
                  testbed_periods=args.testbed_periods or (25 if args.quick else 100),
                  simulate_periods=4 if args.quick else None, selector=args.selector)
    report: dict[str, dict] = {}
    for name in names:
        t0 = time.perf_counter()
        log.info("study", name=name, quick=args.quick, seeds=seeds, methods=",".join(methods), out=str(out))
        try:
            res = run_study(STUDIES[name], st, checkpoints=checkpoints)
        except RuntimeError as err:
            raise UserError(f"experiment {name}: {err}") from None
        files = write_study(res, out)
        report[name] = {"seconds": round(time.perf_counter() - t0, 1), "notes": res.notes,
                        "files": [str(out / f"{name}{s}") for s in (".csv", "_summary.csv", "_pvalues.csv", ".md")]
                        + [str(f) for f in files]}
        if not args.json:
            print(f"\n## {STUDIES[name].description} ({seeds} seeds{', quick' if args.quick else ''})\n")
            print(markdown_table(res))
            for n in res.notes:
                print(f"note: {n}")
            print(f"\nwrote {out}/{name}.csv, _summary.csv, _pvalues.csv, .md and {len(files)} figures")
    for run_dir in [Path(p) for p in (args.runs or "").split(",") if p]:
        f = figures.training_figure(run_dir, out / f"training-{run_dir.name}.png")
        if f is None:
            raise UserError(f"--runs {run_dir}: no train.csv there")
        report.setdefault("training", {"files": []})["files"].append(str(f))
        if not args.json:
            print(f"wrote {f}")
    if args.json:
        print(json.dumps(report, indent=2))
    return 0
