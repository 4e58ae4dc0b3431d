"""An agent process from its command line: `dorl agent ...` and `python -m dorl_runtime.agent ...`.

Both parse the same options (options.py) and end in `run`; the second never loads the rest of
the CLI (the scenario configuration's pydantic and yaml, every other sub-command), which keeps
each of many agent processes small.
"""

from __future__ import annotations

import argparse
import sys

import zenoh

from dorl_runtime.agent import AGENT_HELP
from dorl_runtime.agent.options import StartupError, add_agent_options, check_agent_mode, client_options, resolve_id


def run(args: argparse.Namespace) -> int:
    """Join the swarm and serve until stopped; StartupError when the options or the router refuse."""
    # the process (asyncio, numpy, the runtime; structlog below): ~0.3 s that `--help` need not pay
    import asyncio
    from dorl_runtime.agent.flight import FlightTimeouts
    from dorl_runtime.agent.learning import LearningError
    from dorl_runtime.agent.process import AgentOptions, run_agent
    from dorl_runtime.agent.runtime import AgentData

    check_agent_mode(args)
    agent = resolve_id(args.id, args.id_offset)
    data = brain = None
    try:
        zopts = client_options(args)
        if args.method is None:
            data = AgentData.from_dataset(args.dataset, agent, args.plans, args.target)
        else:
            brain = _drone_brain(args, agent)
    except (ValueError, OSError) as err:  # DatasetError, ConfigError, PolicyFileError are ValueErrors
        raise StartupError(str(err)) from None
    opts = AgentOptions(
        agent=agent, swarm=args.swarm, zenoh=zopts, dataset=args.dataset, max_plans=args.plans,
        incarnation=args.incarnation, epos_timeout_s=args.epos_timeout,
        flight=FlightTimeouts(run_s=args.run_timeout, sense_s=args.sense_timeout),
        learn=args.train, weights_timeout_s=args.weights_timeout,
    )
    try:
        return asyncio.run(run_agent(opts, data, brain))
    except zenoh.ZError as err:  # cannot reach the router, or refused by it
        raise StartupError(f"agent {agent}: cannot join the swarm: {err}") from None
    except LearningError as err:
        raise StartupError(f"agent {agent}: {err}") from None


def _drone_brain(args: argparse.Namespace, agent: int):
    """A flying drone's brain from its scenario (the world's) and, for do-rl, its policy file
    (a learning drone's policy comes from the learner)."""
    # pydantic (the scenario) and the world model's numpy code: only a flying drone needs them
    from dorl_runtime.agent.drone import DroneBrain
    from dorl_runtime.config import apply_overrides, load_config
    from dorl_runtime.policy.numpy_policy import NumpyPolicy

    cfg = apply_overrides(load_config(args.config), list(args.overrides))
    if args.train:  # the learner sends the policy (agent/learning.py); training samples its actions
        return DroneBrain(cfg, agent, args.method, None, sample=True, learning=True)
    policy = NumpyPolicy.load(args.policy) if args.method == "do-rl" else None
    return DroneBrain(cfg, agent, args.method, policy, sample=args.sample)


def standalone_parser() -> argparse.ArgumentParser:
    """The parser of `python -m dorl_runtime.agent`: `dorl agent`'s options alone."""
    parser = argparse.ArgumentParser(prog="python -m dorl_runtime.agent")
    parser.add_argument("--log-json", action="store_true")
    parser.add_argument("--log-level", default="info")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("agent", help=AGENT_HELP)
    add_agent_options(p)
    p.set_defaults(func=run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = standalone_parser().parse_args(["agent", *(sys.argv[1:] if argv is None else argv)])
    # structlog with rich's tracebacks: ~0.1 s, paid once the agent runs, not by --help
    from dorl_runtime.logs import configure_logging

    configure_logging(args.log_json, args.log_level)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except StartupError as err:
        print(f"dorl agent: error: {err}", file=sys.stderr)
        return 2
