"""Flags and scenario loading that several subcommands share (`skycell simulate`, `up`, `train`,
`eval`, `hub`, `agent`, `experiment`, ...), so each front adds them the same way and none
reaches into another module's private helpers."""

from __future__ import annotations

import argparse
from collections.abc import Sequence


def scenario_args(p: argparse.ArgumentParser, default: str | None = "paper-gmm") -> None:
    """--scenario, --set, --csv, --seed, --steps, --summary-json and --quiet."""
    p.add_argument(
        "--scenario",
        default=default,
        help=f"a shipped scenario name or a TOML file (default {default})",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario field, e.g. --set uavs.count=12 (repeatable)",
    )
    p.add_argument(
        "--csv", default=None, help="real user positions for the scenario's csv user group(s)"
    )
    p.add_argument("--seed", type=int, default=None, help="run seed (default: the scenario's)")
    p.add_argument("--steps", type=int, default=None, help="steps per episode")
    p.add_argument(
        "--summary-json", default=None, metavar="PATH", help="write the run's summary as JSON"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def add_reward_flag(p: argparse.ArgumentParser, picks: str) -> None:
    """--reward SET: the reward set (agent/shipped.py REWARD_SETS), `picks` saying what it
    chooses for this command."""
    from skycell.agent.shipped import REWARD_SETS

    p.add_argument(
        "--reward",
        choices=list(REWARD_SETS),
        default=None,
        help=f"{picks}: 'ee' (aligned with energy efficiency) or 'paper' (Eq. 9-10, MADDPG "
        "interference-free); default: the scenario's",
    )


def reward_flag_overrides(args: argparse.Namespace) -> None:
    """Put --reward's `--set` overrides before the user's own, so an explicit --set wins."""
    from skycell.agent.shipped import reward_overrides

    if getattr(args, "reward", None):
        args.overrides = [*reward_overrides(args.reward), *args.overrides]


def add_model_mismatch_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--allow-model-mismatch",
        action="store_true",
        help="run a checkpoint trained on another world model (channel, energy, SPEC "
        "version) anyway, with a warning",
    )


def add_zenoh_args(
    p: argparse.ArgumentParser, mode: str, listen: list[str] | None, connect: list[str] | None
) -> None:
    """--mode, --listen, --connect, --verbose and the credentials (--ca, --cert, --key or
    --insecure) of the Zenoh processes (hub, agent)."""
    p.add_argument(
        "--mode",
        choices=["peer", "client", "router"],
        default=mode,
        help=f"Zenoh session mode (default {mode})",
    )
    p.add_argument(
        "--listen",
        action="append",
        default=listen,
        metavar="ENDPOINT",
        help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=connect,
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to (repeatable)",
    )
    p.add_argument("--verbose", action="store_true", help="log membership and timing")
    g = p.add_argument_group(
        "credentials",
        "mutual TLS and access control (protocol/security.py); made by "
        "`skycell credentials init DIR`. Secure is the default: give all three, or --insecure",
    )
    g.add_argument("--ca", default=None, metavar="PEM", help="the swarm's CA certificate")
    g.add_argument(
        "--cert", default=None, metavar="PEM", help="this process's certificate (hub, agent-J)"
    )
    g.add_argument("--key", default=None, metavar="PEM", help="this process's private key")
    g.add_argument(
        "--insecure",
        action="store_true",
        help="plain TCP, no authentication, no access control (anyone who reaches the "
        "endpoints can join, read and speak for any member)",
    )


def load_scenario(args: argparse.Namespace, extra: Sequence[str] = (), data: dict | None = None):
    """The scenario of --scenario (or, when that is not given, `data`: a checkpoint's),
    with --steps, --seed, --set and `extra` applied."""
    from skycell.tools import scenario as sc

    overrides = list(args.overrides)
    if args.steps is not None:
        overrides.append(f"steps={args.steps}")
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    overrides.extend(extra)
    if args.scenario is None:
        return sc.load(None, overrides, csv=args.csv, data=data)
    return sc.load(args.scenario, overrides, csv=args.csv)


def positive_int(text: str) -> int:
    """argparse type of a count that must be at least 1 (--runs): argparse then prints one
    line naming the flag, exit status 2."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an int >= 1, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be an int >= 1, got {n}")
    return n


# Seeded runs of one vectorised batch at most (simulate, eval, compare, ship): each run of
# paper-gmm holds about 0.25 MB of world state, so 10,000 take about 2.7 GB; `--runs
# 1000000000` died of MemoryError after 4.6 GB.
MAX_RUNS = 10_000


def runs_int(text: str) -> int:
    """argparse type of --runs: an int in 1..MAX_RUNS (argparse prints one line naming the
    flag and the range, exit status 2)."""
    n = positive_int(text)
    if n > MAX_RUNS:
        raise argparse.ArgumentTypeError(f"must be an int in 1..{MAX_RUNS}, got {n}")
    return n


def typed_command() -> str:
    """This process's command line as a user types it: `skycell` and its arguments, whatever
    path or `python -m` started it (a recorded command must not hold the maker's paths)."""
    import shlex
    import sys

    return " ".join(["skycell", *(shlex.quote(a) for a in sys.argv[1:])])
