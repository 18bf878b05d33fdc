"""The in-process swarm: one hub and N agent state machines over the in-process bus.

The same Coordinator and AgentMachine objects, and the very same encoded bytes, as the Zenoh
swarm; only the transport differs. The bus delivers everything it holds before any deadline
is declared, so a run here never misses a message and is exactly reproducible: it is the
reference the Zenoh swarm is checked against.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

from skycell.agent.grouped import DdqnGroup
from skycell.agent.maddpg_group import MaddpgGroup
from skycell.agent.methods import make_policy
from skycell.agent.policy import Policy
from skycell.agent.runtime import AgentMachine
from skycell.hub.coordinator import Coordinator
from skycell.hub.recording import Recorder
from skycell.hub.world import StepInfo, World
from skycell.protocol import keys
from skycell.protocol.accounting import Ledger
from skycell.protocol.bus import LocalBus
from skycell.protocol.rejects import RejectLog
from skycell.protocol.swarm import agent_seed
from skycell.tools.scenario import Scenario


@dataclass
class SwarmRun:
    """Everything a finished run leaves for summaries, tests and checkpoints."""

    scenario: Scenario
    hub: Coordinator
    agents: list[AgentMachine]
    ledger: Ledger
    rejects: RejectLog
    wall_s: float = 0.0
    trajectory: list = field(default_factory=list)

    @property
    def policies(self) -> list[Policy]:
        return [a.policy for a in self.agents]


def topology_for(policy: Policy) -> str:
    return "global" if policy.sends == "all" else "anr"


def build_policies(scenario: Scenario, n_agents: int, learn: bool) -> list[Policy]:
    policies = [
        make_policy(scenario.method, j, n_agents, agent_seed(scenario.seed, j), scenario.agent)
        for j in range(n_agents)
    ]
    for p in policies:
        p.learning = learn
    return policies


def run_local(
    scenario: Scenario,
    policies: list[Policy] | None = None,
    learn: bool = False,
    record_trajectory: bool = False,
    on_step: Callable[[Coordinator, StepInfo], None] | None = None,
    recorder: Recorder | None = None,
    first_episode: int = 0,
    n_episodes: int | None = None,
    stop: Callable[[], bool] | None = None,
    group: DdqnGroup | MaddpgGroup | None = None,
) -> SwarmRun:
    """Run episodes `first_episode` .. `first_episode + n_episodes - 1` (default: all of
    `scenario.episodes`) of `scenario.world.steps` steps in this process. Episode numbers
    key the world's random streams, so a training run resumed at episode k sees exactly the
    episodes an uninterrupted one would.

    With a `recorder` (hub/recording/) the hub records what it would see over Zenoh: every
    observation it sends and action it gets (the very bytes), each step's world, and the
    agents' telemetry accounting; the caller closes it.

    `stop`, polled before each step, ends the run early when it returns True (a signal
    caught by `skycell up`): the counters then hold the steps run so far.

    With a `group` (agent/grouped.py or agent/maddpg_group.py: the policies' learners trained
    together) the agents act in two phases: once every agent has built its state and stored
    its transition, the group runs the step's gradient steps as one stacked update, then
    every agent acts, with the updated weights as on the per-agent path. The hub sees the
    same actions; only their order on the bus follows the agent ids."""
    n = scenario.world.uavs.count
    prefix = scenario.swarm.key_prefix
    if policies is None:
        policies = build_policies(scenario, n, learn)
    if len(policies) != n:
        raise ValueError(f"{len(policies)} policies for {n} UAVs")
    if group is not None and [id(getattr(p, "learner", None)) for p in policies] != [
        id(lr) for lr in group.learners
    ]:
        raise ValueError("group: its learners are not these policies' learners, in order")
    bus = LocalBus()
    ledger = Ledger()
    if recorder is not None:
        recorder.tap(ledger)
    rejects = RejectLog()
    agents = []
    for j, policy in enumerate(policies):
        ep = bus.endpoint(f"agent-{j}")
        machine = AgentMachine(policy, ep.publish, n, prefix=prefix, ledger=ledger, rejects=rejects)
        ep.subscribe(keys.obs(j, prefix), lambda _k, b, m=machine: m.on_observation(b))
        ep.subscribe(keys.telemetry(j, prefix), lambda _k, b, m=machine: m.on_telemetry(b))
        machine.two_phase = group is not None
        agents.append(machine)

    def pump() -> None:
        bus.pump()
        if group is not None:
            group.flush()
            if any(a.prepared is not None for a in agents):
                for a in agents:
                    a.complete()
                bus.pump()

    trajectory: list = []

    def step_hook(hub: Coordinator, info: StepInfo) -> None:
        if record_trajectory:
            trajectory.append((hub.episode, int(info.step), info.pos[0].copy()))
        if on_step is not None:
            on_step(hub, info)
        if recorder is not None:
            recorder.messages(hub.log)
            hub.log.clear()
            recorder.on_step(hub, info)

    hub_ep = bus.endpoint("hub")
    if recorder is not None:
        for j in range(n):
            recorder.event("join", agent=j, method=scenario.method, transport="local")
    world = World(scenario.world, seeds=[scenario.seed])
    if n_episodes is None:
        n_episodes = scenario.episodes - first_episode
    hub = Coordinator(
        world,
        first_episode + n_episodes,
        hub_ep.publish,
        topology_for(policies[0]),
        prefix=prefix,
        rejects=rejects,
        on_step=step_hook,
    )
    if recorder is not None:
        hub.log = []  # the hub's messages, handed to the recorder a step at a time
    world.episode = hub.episode = first_episode - 1
    hub_ep.subscribe(keys.Keys(prefix).all_actions(), hub.on_action)
    t0 = time.perf_counter()
    hub.start_episode()
    while not hub.finished:
        if stop is not None and stop():  # asked to end early: the steps so far stand
            break
        pump()
        if any(a.busy for a in agents):
            for a in agents:
                a.on_deadline()
            pump()
        if not hub.ready:
            hub.on_deadline()
        hub.advance()
    pump()
    if recorder is not None:  # what came after the last step: its actions and End
        recorder.messages(hub.log)
        hub.log.clear()
    return SwarmRun(scenario, hub, agents, ledger, rejects, time.perf_counter() - t0, trajectory)
