"""`skycell hub` and `skycell agent`: the command-line fronts of the two Zenoh processes.

Here are their flags, the scenario's loading and checking, and the hooks that need tools/ (the
run's summary, the MCAP recording); the processes themselves are hub/process.py and
agent/process.py, which import neither tools/ nor each other.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from skycell.protocol.config import ConfigError, to_mapping
from skycell.tools.args import (
    add_reward_flag,
    add_zenoh_args,
    reward_flag_overrides,
    scenario_args,
)

# `skycell hub`'s scenario flags when no --scenario-json is given (`skycell up` hands its hub
# the whole resolved scenario instead, and a flag beside it would have nothing to set).
HUB_DEFAULTS = {"scenario": "paper-gmm", "agents": 8, "method": "random", "episodes": 1}
# what each flag would override in a --scenario-json scenario
_JSON_CONFLICTS = {
    "scenario": "--scenario",
    "agents": "--agents",
    "method": "--method",
    "episodes": "--episodes",
    "steps": "--steps",
    "seed": "--seed",
    "csv": "--csv",
}


def register(sub: Any) -> None:
    _register_hub(sub)
    _register_agent(sub)


def hub_scenario(args: argparse.Namespace):
    """The hub's scenario: --scenario-json as it is (with --set), or --scenario with
    --agents, --method, --episodes, --steps, --seed and --set. A flag given beside
    --scenario-json is an error naming both, never silently dropped."""
    from skycell.tools import scenario as sc
    from skycell.tools.args import load_scenario

    reward_flag_overrides(args)
    if args.scenario_json:
        given = [flag for dest, flag in _JSON_CONFLICTS.items() if getattr(args, dest) is not None]
        if given:
            raise ConfigError(
                given[0],
                getattr(args, given[0].lstrip("-").replace("-", "_")),
                "conflicts with --scenario-json, which holds the whole scenario already; "
                "give one of them (or change the scenario with --set)",
            )
        data = json.loads(Path(args.scenario_json).read_text())
        return sc.load(data=data, overrides=args.overrides)
    if args.scenario is None:
        args.scenario = HUB_DEFAULTS["scenario"]
    agents = HUB_DEFAULTS["agents"] if args.agents is None else args.agents
    method = HUB_DEFAULTS["method"] if args.method is None else args.method
    episodes = HUB_DEFAULTS["episodes"] if args.episodes is None else args.episodes
    extra = [f"uavs.count={agents}", f"method={method}", f"episodes={episodes}"]
    return load_scenario(args, extra)


def welcome_mapping(scenario: Any) -> dict[str, Any]:
    """The scenario as the hub welcomes agents with it: `to_dict()` with the agents' config
    whole (its derived normalisers included), so an agent builds its AgentConfig with
    `from_mapping` alone and never needs the world's physics to derive them."""
    return {**scenario.to_dict(), "agent": to_mapping(scenario.agent)}


def cmd_hub(args: argparse.Namespace) -> int:
    import functools

    import torch

    from skycell.hub.process import run_hub
    from skycell.tools.summary import write_json
    from skycell.tools.swarm.up import open_recorder

    torch.set_num_threads(1)
    scenario = hub_scenario(args)
    _warn_if_insecure(args, "hub")

    def recorder() -> Any:
        # the MCAP hook, opened like the in-process hub's ("auto" is runs/<time>/run.mcap)
        security = "off" if args.insecure else "mtls+acl"  # bad credentials stop it first
        return open_recorder(scenario, args.log, "zenoh", signals=False, security=security)

    return run_hub(
        scenario.world,
        scenario.swarm,
        welcome_mapping(scenario),
        args,
        open_recorder=recorder if args.log else None,
        write_summary=lambda out: write_json(args.summary_json, out),
        format_summary=functools.partial(_summary_table, scenario, args.log),
    )


def _summary_table(scenario: Any, log: str | None, out: dict[str, Any]) -> str:
    """The table `skycell up` prints (tools/cli.cmd_up), and the command that replays the
    recording, for the end of the hub's log (a container's, above all)."""
    from skycell.agent.shipped import reward_of
    from skycell.tools.summary import format_table
    from skycell.tools.swarm.up import replay_hint

    title = f"hub {scenario.name}: {out.get('agents')} agents, {scenario.method}"
    reward = reward_of(scenario.method, scenario.to_dict())
    if reward:
        title += f", reward {reward!r}"
    text = format_table(out, title)
    if log:
        text += "\n" + replay_hint(log)
    return text


def cmd_agent(args: argparse.Namespace) -> int:
    from skycell.agent.process import run_agent

    _warn_if_insecure(args, "agent")
    return run_agent(args)


def _warn_if_insecure(args: argparse.Namespace, who: str) -> None:
    """One loud line on stderr for a process started with --insecure (alone: with
    credentials beside it the process refuses to start, naming the flag)."""
    import sys

    from skycell.protocol.security import insecure_warning

    if args.insecure and not any(getattr(args, f, None) for f in ("ca", "cert", "key")):
        print(insecure_warning(who), file=sys.stderr, flush=True)


def _register_hub(sub: Any) -> None:
    p = sub.add_parser("hub", help="the hub process: world, clock, membership (Zenoh)")
    scenario_args(p)
    p.add_argument(
        "--agents",
        type=int,
        default=None,
        help=f"agents to wait for (UAV count; default {HUB_DEFAULTS['agents']})",
    )
    p.add_argument(
        "--method",
        choices=["cmad", "mad", "maddpg", "random", "hover", "spread"],
        default=None,
        help=f"default {HUB_DEFAULTS['method']}",
    )
    p.add_argument("--episodes", type=int, default=None, help=f"default {HUB_DEFAULTS['episodes']}")
    add_reward_flag(p, "the reward the swarm's learners learn with (sent in the Welcome)")
    p.add_argument("--log", default=None, metavar="PATH.mcap", help="record the run to MCAP")
    p.add_argument(
        "--scenario-json",
        default=None,
        metavar="PATH",
        help="a scenario already resolved (what `skycell up` hands its hub)",
    )
    p.add_argument(
        "--trajectory",
        default=None,
        metavar="PATH.npy",
        help="write the UAV positions of every step (tests)",
    )
    p.add_argument(
        "--barrier",
        default=None,
        metavar="DIR",
        help="test hook: hold before step 0 and after the last step",
    )
    p.add_argument(
        "--ready-file",
        default=None,
        metavar="PATH",
        help="write the hub's Zenoh id here once it listens",
    )
    p.add_argument(
        "--pace",
        type=float,
        default=0.0,
        metavar="S",
        help="at most one step every S seconds (demos, fault tests; default 0)",
    )
    p.add_argument(
        "--progress",
        action="store_true",
        help="print '@progress episode step total' lines (for `skycell up`)",
    )
    p.add_argument(
        "--exit-with-parent",
        action="store_true",
        help="stop when the process that started the hub is gone",
    )
    add_zenoh_args(p, "peer", None, None)
    p.set_defaults(func=cmd_hub, scenario=None)


def _register_agent(sub: Any) -> None:
    p = sub.add_parser("agent", help="one UAV agent process (Zenoh)")
    p.add_argument(
        "--method",
        default=None,
        help="the method this agent runs; the hub refuses a mismatch (default: any)",
    )
    p.add_argument(
        "--want-id",
        type=int,
        default=os.environ.get("SKYCELL_AGENT_ID") or "-1",  # argparse applies type=int
        metavar="J",
        help="ask for this id (a restarted agent asks for its old one); with credentials, the "
        "id the certificate must name (default: $SKYCELL_AGENT_ID, compose.yaml's per agent)",
    )
    p.add_argument(
        "--id-file",
        default=None,
        metavar="PATH",
        help="remember the id here and ask for it again after a restart",
    )
    p.add_argument(
        "--checkpoint",
        default=None,
        metavar="DIR",
        help="load this agent's trained policy from a checkpoint folder (default: the shipped "
        "agents, where the hub's scenario fits them)",
    )
    p.add_argument(
        "--untrained",
        action="store_true",
        help="fly a freshly initialised network even where shipped agents fit",
    )
    add_reward_flag(p, "the shipped set this agent flies (not what it learns with: the hub's)")
    p.add_argument(
        "--allow-model-mismatch",
        action="store_true",
        help="fly a checkpoint trained on another world model anyway",
    )
    p.add_argument(
        "--learn",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="keep learning while running (default: off)",
    )
    p.add_argument("--prefix", default="sc", help="key prefix of the swarm (default sc)")
    p.add_argument(
        "--lease-s",
        type=float,
        default=1.0,
        help="Zenoh transport lease in seconds (the swarm's lease_s)",
    )
    p.add_argument(
        "--join-timeout", type=float, default=60.0, help="seconds to wait for the hub's Welcome"
    )
    p.add_argument(
        "--health-file",
        default=None,
        metavar="PATH",
        help="written once the agent is ready (container health check)",
    )
    add_zenoh_args(p, "peer", None, None)
    p.set_defaults(func=cmd_agent)
