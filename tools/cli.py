"""The `skycell` command line.

Each subcommand is a thin front for one module; run `skycell COMMAND --help` for its flags.
Errors in user input (scenario files, --set overrides, checkpoints) end with a one-line
message naming the field, the value and what is allowed, and exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import Any

from skycell.protocol.config import ConfigError
from skycell.tools.args import (
    add_model_mismatch_flag,
    add_reward_flag,
    load_scenario,
    reward_flag_overrides,
    runs_int,
    scenario_args,
)

# Every subcommand, in `skycell --help` order, and the module that adds it: that module's
# `register(subparsers)` adds a parser whose `func(args) -> int` runs the command (this module's
# own are below). build_parser checks the table against what each module added, so it cannot
# go stale. Imports stay inside the command functions so `skycell --help` starts fast.
COMMANDS: dict[str, str] = {
    "scenarios": "skycell.tools.cli",
    "simulate": "skycell.tools.cli",
    "up": "skycell.tools.cli",
    "train": "skycell.tools.cli",
    "eval": "skycell.tools.cli",
    "ship": "skycell.tools.learn.ship",
    "compare": "skycell.tools.learn.compare",
    "hub": "skycell.tools.swarm.processes",
    "agent": "skycell.tools.swarm.processes",
    "credentials": "skycell.tools.swarm.credentials",
    "replay": "skycell.tools.recording.replay",
    "overhead": "skycell.tools.recording.overhead",
    "experiment": "skycell.tools.experiment.command",
    "channel-map": "skycell.tools.diagnose.channel_map",
    "model-facts": "skycell.tools.diagnose.model_facts",
}


def cmd_scenarios(args: argparse.Namespace) -> int:
    from skycell.tools import scenario as sc

    for name in sc.available():
        s = sc.load(name) if name != "dublin" else None
        desc = s.description if s else "126 real positions from a CSV you name + 274 synthetic"
        print(f"{name:<14} {desc}")
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from skycell.tools.learn.simulate import simulate
    from skycell.tools.summary import format_table, write_json

    scenario = load_scenario(args)
    out = simulate(scenario, runs=args.runs, policy=args.policy, progress=not args.quiet)
    print(format_table(out, f"simulate {scenario.name}: {args.runs} run(s), {args.policy}"))
    write_json(args.summary_json, out)
    return 0


def cmd_up(args: argparse.Namespace) -> int:
    from skycell.tools.summary import format_table, write_json
    from skycell.tools.swarm.up import replay_hint, run_status, run_up, shipped_checkpoint

    reward_flag_overrides(args)
    extra = [f"uavs.count={args.agents}"]
    if args.method is not None:
        extra.append(f"method={args.method}")
    if args.episodes is not None:
        extra.append(f"episodes={args.episodes}")
    scenario = load_scenario(args, extra)
    if args.checkpoint:
        from skycell.agent.checkpoint import load_checkpoint
        from skycell.tools.scenario import check_checkpoint_model

        ckpt = load_checkpoint(args.checkpoint, expect_method=scenario.method)
        check_checkpoint_model(ckpt, scenario, args.allow_model_mismatch)
        if args.learn:
            ckpt.refuse_learning()
            ckpt.refuse_other_reward(scenario.agent)
        args.checkpoint = str(ckpt.directory)  # train --out's folder stands for its checkpoint
    elif not args.untrained:
        args.checkpoint = shipped_checkpoint(scenario, args.learn)
    out = run_up(
        scenario,
        transport=args.transport,
        checkpoint=args.checkpoint,
        learn=args.learn,
        progress=not args.quiet,
        log=args.log,
        allow_model_mismatch=args.allow_model_mismatch,
        secure=not args.insecure,
    )
    from skycell.agent.shipped import reward_of

    title = f"up ({args.transport}) {scenario.name}: {args.agents} agents, {scenario.method}"
    reward = reward_of(scenario.method, scenario.to_dict())
    if reward:  # a learner: say what it learnt (or learns) with
        title += f", reward {reward!r}"
    print(format_table(out, title))
    if out.get("log"):
        print(replay_hint(out["log"]))
    write_json(args.summary_json, out)
    return run_status(out)  # not 0 where a forged End stopped the run (docs/ZENOH.md)


def cmd_train(args: argparse.Namespace) -> int:
    import time

    from skycell.tools.learn.train import train
    from skycell.tools.summary import write_json

    reward_flag_overrides(args)
    extra = [f"method={args.method}"]
    if args.episodes is not None:
        extra.append(f"episodes={args.episodes}")
    if args.device is not None:
        extra += [f"ddqn.device={args.device}", f"maddpg.device={args.device}"]
    scenario = load_scenario(args, extra)
    out = args.out or f"runs/train-{args.method}-{time.strftime('%Y%m%d-%H%M%S')}"
    last = train(
        scenario,
        out,
        progress=not args.quiet,
        stop_after=args.stop_after,
        grouped=not args.per_agent_updates,
    )
    print(
        f"train: {scenario.episodes} episode(s) of {scenario.method} on {scenario.name}; "
        f"checkpoint in {out}/checkpoint, curves in {out}/curves.csv and curves.png"
    )
    if last:
        print(
            f"  last episode: EE {last['energy_efficiency_bits_per_joule']:,.0f} bit/J, "
            f"coverage {last['coverage_pct']:.2f} %, mean reward {last['reward_mean']:.2f}"
        )
    write_json(args.summary_json, last)
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from skycell.hub.config import WORLD_MODEL_VERSION
    from skycell.tools.learn.evaluate import evaluate
    from skycell.tools.scenario import check_checkpoint_model
    from skycell.tools.summary import format_table, write_json

    policies = None
    if args.checkpoint:
        from skycell.agent.checkpoint import load_checkpoint

        ckpt = load_checkpoint(args.checkpoint)
        if args.scenario is None and ckpt.world_model.get("world_model") != WORLD_MODEL_VERSION:
            # an older checkpoint's own scenario names models this version no longer has
            ckpt.check_world_model({"world_model": WORLD_MODEL_VERSION}, args.allow_model_mismatch)
        # by default, evaluate in the world it was trained in
        scenario = load_scenario(args, [f"method={ckpt.method}"], data=ckpt.scenario)
        check_checkpoint_model(ckpt, scenario, args.allow_model_mismatch)
        policies = ckpt.policies(scenario.agent)
        if len(policies) != scenario.world.uavs.count:
            raise ConfigError(
                "uavs.count",
                scenario.world.uavs.count,
                f"the checkpoint holds {len(policies)} agents",
            )
    elif args.method is not None:
        scenario = load_scenario(args, [f"method={args.method}"])
    else:
        raise ConfigError("--method", None, "give --checkpoint DIR or --method random|hover|spread")
    out = evaluate(
        scenario,
        policies,
        runs=args.runs,
        seed=args.eval_seed,
        progress=not args.quiet,
        device=args.device,
    )
    print(
        format_table(
            out, f"eval {scenario.method} on {scenario.name}: {args.runs} runs (mean, 95% CI)"
        )
    )
    write_json(args.summary_json, out)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="skycell",
        description="UAV aerial base stations learning energy-efficient 3D trajectories "
        "(CMAD-DDQN and baselines) as a swarm of processes.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for module in dict.fromkeys(COMMANDS.values()):
        before = set(sub.choices)
        own = module == "skycell.tools.cli"
        (register if own else importlib.import_module(module).register)(sub)
        added = set(sub.choices) - before
        listed = {name for name, m in COMMANDS.items() if m == module}
        if added != listed:
            raise RuntimeError(f"{module} adds {sorted(added)}; COMMANDS lists {sorted(listed)}")
    for name in READS_CHECKPOINTS:
        sub.choices[name].add_argument(
            "--allow-unverified",
            action="store_true",
            help="load a checkpoint or resume a training folder that has no manifest.json "
            "(its files cannot be checked for damage), or adopt a campaign's finished cells "
            "that its cells.sha256.json does not list, with a warning",
        )
    return parser


# The commands that read checkpoints or training folders back: each takes --allow-unverified
# (agent/checkpoint.py), which main() passes on to the processes they start.
READS_CHECKPOINTS = ("up", "train", "eval", "ship", "compare", "agent", "experiment")


def register(sub: Any) -> None:
    """The subcommands this module runs itself."""
    p = sub.add_parser("scenarios", help="list the shipped scenarios")
    p.set_defaults(func=cmd_scenarios)

    p = sub.add_parser("simulate", help="the world alone, R runs in one batch")
    scenario_args(p)
    p.add_argument("--runs", type=runs_int, default=1)
    p.add_argument("--policy", choices=["random", "hover", "spread"], default="random")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("up", help="run a swarm: one hub and N agents")
    scenario_args(p)
    p.add_argument(
        "--transport",
        choices=["zenoh", "local"],
        default="zenoh",
        help="zenoh: one OS process per agent on loopback; local: in-process bus",
    )
    p.add_argument("--agents", type=int, default=8)
    p.add_argument(
        "--method",
        choices=["cmad", "mad", "maddpg", "random", "hover", "spread"],
        default=None,
        help="default: the scenario's (cmad for the paper's scenarios)",
    )
    p.add_argument("--episodes", type=int, default=1)
    add_reward_flag(p, "the reward the learners learn with, and so the shipped set that flies")
    p.add_argument(
        "--checkpoint",
        default=None,
        metavar="DIR",
        help="load trained agents from this folder (default: the shipped agents, where the "
        "run fits them: checkpoints/<scenario>/<reward>/<method>/)",
    )
    p.add_argument(
        "--untrained",
        action="store_true",
        help="fly freshly initialised networks even where shipped agents fit",
    )
    add_model_mismatch_flag(p)
    p.add_argument(
        "--learn",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="keep learning while running (default: off)",
    )
    p.add_argument(
        "--log",
        default="auto",
        metavar="PATH.mcap",
        help="record the run to this MCAP file (default: runs/<time>/run.mcap)",
    )
    p.add_argument(
        "--no-log", dest="log", action="store_const", const=None, help="do not record the run"
    )
    p.add_argument(
        "--insecure",
        action="store_true",
        help="Zenoh without credentials: plain TCP, no access control (for comparison; by "
        "default every run gets its own CA and certificates, docs/ZENOH.md)",
    )
    p.set_defaults(func=cmd_up)

    p = sub.add_parser("train", help="train a method through the in-process swarm")
    scenario_args(p)
    p.add_argument("--method", choices=["cmad", "mad", "maddpg"], default="cmad")
    p.add_argument("--episodes", type=int, default=None, help="default: the scenario's")
    add_reward_flag(p, "the reward the learners learn with")
    p.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="checkpoint and curves folder; an existing one resumes",
    )
    p.add_argument(
        "--stop-after",
        type=int,
        default=None,
        metavar="N",
        help="stop once N episodes are done (run the same command again to go on)",
    )
    p.add_argument(
        "--device",
        default=None,
        help="torch device of the learners, e.g. cuda (default: the scenario's, cpu)",
    )
    p.add_argument(
        "--per-agent-updates",
        action="store_true",
        help="run each learning agent's gradient step on its own instead of all agents' stacked "
        "in one (the default; same math, results agree to float rounding)",
    )
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="evaluate trained agents over R runs in one batch")
    scenario_args(p, default=None)
    p.add_argument("--checkpoint", default=None, metavar="DIR")
    add_model_mismatch_flag(p)
    p.add_argument(
        "--method",
        choices=["random", "hover", "spread"],
        default=None,
        help="evaluate a reference policy instead of a checkpoint",
    )
    p.add_argument("--runs", type=runs_int, default=20)
    p.add_argument(
        "--eval-seed",
        type=int,
        default=None,
        help="run r is seeded EVAL_SEED + r (default: scenario seed + 1000000)",
    )
    p.add_argument("--device", default="cpu", help="torch device for inference")
    p.set_defaults(func=cmd_eval)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "allow_unverified", False):
        return _run(args)
    import os

    from skycell.agent.checkpoint import UNVERIFIED_ENV

    before = os.environ.get(UNVERIFIED_ENV)
    os.environ[UNVERIFIED_ENV] = "1"  # for this command and the processes it starts
    try:
        return _run(args)
    finally:  # main() called in-process (tests) leaves the environment as it was
        if before is None:
            os.environ.pop(UNVERIFIED_ENV, None)
        else:
            os.environ[UNVERIFIED_ENV] = before


def _run(args: argparse.Namespace) -> int:
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"skycell: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:
        from skycell.agent.checkpoint import CheckpointError

        if isinstance(exc, CheckpointError):
            print(f"skycell: error: {exc}", file=sys.stderr)
            return 2
        raise
    except KeyboardInterrupt as exc:
        from skycell.tools.interrupted import Interrupted

        if not isinstance(exc, Interrupted):
            print("skycell: interrupted", file=sys.stderr)
            return 130
        where = ""
        if getattr(args, "summary_json", None):
            from skycell.tools.summary import write_json

            write_json(args.summary_json, exc.summary)
            where = f"; the summary so far is in {args.summary_json}"
        steps = exc.summary.get("steps", 0)
        print(f"skycell: interrupted by {exc.name} after {steps} steps{where}", file=sys.stderr)
        return exc.exit_status


if __name__ == "__main__":
    sys.exit(main())
