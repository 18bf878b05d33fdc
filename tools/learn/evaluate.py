"""`skycell eval`: trained agents (or a reference policy: random, hover, spread), greedy,
learning off, over R seeded runs in one vectorised batch (docs/MODEL.md, Evaluation).

The batch is the hub's World with a leading axis of R runs, and inference is one set of
tensor ops for all R x U agents (agent/batched.py). States are built by the same functions
the agents use on messages, from float32-rounded values exactly as the codec delivers them,
so run r here is the run an in-process swarm with seed `seeds[r]` would produce (a test
holds the two together). The control overhead of each run is counted exactly: every alive
CMAD-DDQN agent sends one telemetry message per audience member, MADDPG one to every other
alive UAV, and each message's size follows from msgpack's integer widths
(protocol/sizes.py), checked against the codec in the tests.

Run r is seeded `seed + r`; the default seed is the scenario's plus 1,000,000, so evaluation
never replays a training episode.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from skycell.agent.batched import BatchedActor, StackedMLP
from skycell.agent.config import AgentConfig
from skycell.agent.ddqn import seed_streams
from skycell.agent.methods import random_moves
from skycell.agent.policy import Policy
from skycell.agent.reference import spread_moves, spread_targets
from skycell.agent.state import cmad_state_batch, maddpg_obs_batch, own_state_batch
from skycell.hub.world import StepInfo, World
from skycell.protocol import keys
from skycell.protocol.accounting import LONG_PAYLOAD, ZENOH_PUT_OVERHEAD
from skycell.protocol.sizes import telemetry_sizes
from skycell.protocol.swarm import agent_seed
from skycell.tools.progress import progress_bar as tqdm  # a bar on a tty, lines in a log
from skycell.tools.scenario import Scenario
from skycell.tools.summary import METRIC_KEYS, mean_ci95

EVAL_SEED_OFFSET = 1_000_000
RANDOM_CHUNK = 128  # steps of uniforms drawn per generator call (same stream as per step)


class BatchedRandom:
    """The random policy for R runs x U agents, each (run, agent) on the generator its
    RandomPolicy would own, drawn RANDOM_CHUNK steps at a time."""

    def __init__(self, seeds: Sequence[int], n_agents: int, max_distance: float):
        self.rngs = [
            [
                np.random.default_rng(seed_streams(agent_seed(s, j), j, 1)[0])
                for j in range(n_agents)
            ]
            for s in seeds
        ]
        self.max_distance = max_distance
        self.buf = np.zeros((len(seeds), n_agents, 0, 3))
        self.i = 0

    def __call__(self, alive: np.ndarray) -> np.ndarray:
        if self.i >= self.buf.shape[2]:
            self.buf = np.stack(
                [np.stack([g.random((RANDOM_CHUNK, 3)) for g in row]) for row in self.rngs]
            )
            self.i = 0
        u = self.buf[:, :, self.i]
        self.i += 1
        # a dead UAV's RandomPolicy hovers without drawing: keep its stream aligned
        moves = random_moves(u, self.max_distance)
        moves[~alive] = 0.0
        return moves


class BatchedSpread:
    """The spread policy for R runs x U agents: every (run, agent) flies to the target its
    SpreadPolicy would, counting its refused moves from the world's `executed` as the agent
    counts them from its observations, so the moves are the agents' to the bit."""

    def __init__(self, runs: int, n_agents: int, cfg: AgentConfig):
        self.target = spread_targets(n_agents, cfg)  # (U, 3), the same in every run
        self.refused = np.zeros((runs, n_agents), dtype=np.int64)
        self.xy_step, self.z_step = cfg.maddpg.max_distance, cfg.state.z_step

    def __call__(self, info: StepInfo) -> np.ndarray:
        self.refused = np.where(info.executed, 0, self.refused + 1)
        pos32 = info.pos.astype(np.float32).astype(np.float64)  # as the agents are told
        return spread_moves(pos32, self.target, self.refused, info.alive, self.xy_step, self.z_step)


class Evaluator:
    """Greedy actions for the whole batch from trained policies of one method."""

    def __init__(self, scenario: Scenario, policies: Sequence[Policy] | None, seeds, device):
        self.method = scenario.method
        self.cfg = scenario.agent
        # the state the policies were built with (a checkpoint's own CMAD-DDQN form)
        own = getattr(policies[0], "cfg", None) if policies else None
        self.state_cfg = own.state if own is not None else scenario.agent.state
        self.world_cfg = scenario.world
        self.device = torch.device(device)
        n = scenario.world.uavs.count
        if self.method == "random":
            self.random = BatchedRandom(seeds, n, scenario.agent.maddpg.max_distance)
        elif self.method == "spread":
            self.spread = BatchedSpread(len(seeds), n, scenario.agent)
        elif self.method in ("cmad", "mad"):
            self.net = StackedMLP([p.learner.q for p in policies], self.device)
        elif self.method == "maddpg":
            self.actor = BatchedActor.from_policies(policies, device)
        elif self.method != "hover":
            raise ValueError(f"cannot evaluate method {self.method!r}")

    @torch.no_grad()
    def _forward(self, states: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(states, device=self.device).transpose(0, 1)  # (U, R, S)
        return self.net(x).transpose(0, 1).cpu().numpy()

    def moves(self, info: StepInfo, n_users: int) -> np.ndarray:
        pos32 = info.pos.astype(np.float32)
        energy32 = info.energy.astype(np.float32)
        st = self.state_cfg
        if self.method == "random":  # moves cross the wire as float32 (Action.move)
            return self.random(info.alive).astype(np.float32).astype(np.float64)
        if self.method == "spread":  # float32-rounded already (Action.move)
            return self.spread(info)
        if self.method == "hover":
            index = np.full(info.alive.shape, 6)
        elif self.method == "cmad":
            s = cmad_state_batch(pos32, info.score, energy32, info.neighbours, n_users, st)
            index = self._forward(s).argmax(-1)
        elif self.method == "mad":
            index = self._forward(own_state_batch(pos32, info.score, energy32, n_users, st))
            index = index.argmax(-1)
        else:  # maddpg: tanh actor -> heading, distance (as float32, like MaddpgPolicy)
            m = self.cfg.maddpg
            obs = maddpg_obs_batch(pos32, info.score, energy32, info.alive, n_users, st)
            heading, dist = self.actor(obs)
            heading = heading.astype(np.float32).astype(np.float64)
            dist = dist.astype(np.float32).astype(np.float64)
            heading[heading >= 2 * math.pi] = 0.0
            dz = np.clip(m.altitude - pos32[..., 2], -m.max_distance, m.max_distance)
            mv = np.stack([dist * np.cos(heading), dist * np.sin(heading), dz], -1)
            mv[~info.alive] = 0.0
            return mv.astype(np.float32).astype(np.float64)
        index = np.where(info.alive, index, 6)
        return World.discrete_moves(index, self.world_cfg)


def telemetry_links(info: StepInfo, method: str) -> np.ndarray:
    """links[r, j, i]: in run r at this step agent j sends one telemetry message to agent i
    (CMAD: j is in i's neighbour list; MADDPG: both alive, j != i; else none)."""
    R, U = info.alive.shape
    links = np.zeros((R, U, U), dtype=bool)
    if method == "cmad":
        nb = info.neighbours
        rr, ii, kk = np.nonzero(nb >= 0)
        links[rr, nb[rr, ii, kk], ii] = True
    elif method == "maddpg":
        links = info.alive[:, :, None] & info.alive[:, None, :] & ~np.eye(U, dtype=bool)
    return links


def overhead_bits(info: StepInfo, method: str, episode: int, prefix: str) -> np.ndarray:
    """Payload and wire bits (2, R) the agents send at this step, message by message: the payload
    size from msgpack's widths, the wire size by protocol/accounting.py's Zenoh model with the
    receiver's key."""
    R, U = info.alive.shape
    links = telemetry_links(info, method)
    if not links.any():
        return np.zeros((2, R))
    maddpg = method == "maddpg"
    sizes = telemetry_sizes(
        np.arange(U)[None, :],
        episode,
        info.step,
        info.score,
        n_last_action=2 if (maddpg and info.step > 0) else 0,
        score_free=info.score_free if maddpg else 0,
    )  # (R, U) by sender
    key_len = np.array([len(keys.telemetry(i, prefix)) for i in range(U)])  # by receiver
    n = links.sum(axis=2)  # messages sent, by sender
    payload = (n * sizes).sum(axis=1)
    frame = sizes + ZENOH_PUT_OVERHEAD + (sizes >= LONG_PAYLOAD)
    wire = (n * frame).sum(axis=1) + (links.sum(axis=1) * key_len[None, :]).sum(axis=1)
    return np.stack([8 * payload, 8 * wire]).astype(np.float64)


def evaluate(
    scenario: Scenario,
    policies: Sequence[Policy] | None = None,
    runs: int = 20,
    seed: int | None = None,
    progress: bool = True,
    device: str = "cpu",
) -> dict[str, Any]:
    """Mean and 95% CI of every metric of docs/MODEL.md's Evaluation over `runs` runs of one episode
    each."""
    seed = scenario.seed + EVAL_SEED_OFFSET if seed is None else seed
    seeds = [seed + r for r in range(runs)]
    world = World(scenario.world, seeds=seeds)
    ev = Evaluator(scenario, policies, seeds, device)
    info = world.reset()
    steps = scenario.world.steps
    U = world.U
    bits = np.zeros((2, runs))
    bar = tqdm(
        total=steps,
        desc=f"eval {scenario.method} x{runs}",
        unit="step",
        disable=not progress,
        leave=False,
    )
    t0 = time.perf_counter()
    prefix = scenario.swarm.key_prefix
    for _ in range(steps):
        bits += overhead_bits(info, scenario.method, 0, prefix)
        info = world.step(ev.moves(info, world.N))
        bar.update(1)
    bits += overhead_bits(info, scenario.method, 0, prefix)  # the final step's exchange
    bar.close()
    wall = time.perf_counter() - t0
    per_run = world.episode_summary()
    out: dict[str, Any] = {
        "method": scenario.method,
        "runs": runs,
        "seed": seed,
        "scenario": scenario.name,
        "agents": U,
        "steps": steps,
    }
    for key in METRIC_KEYS:
        out[key], out[f"{key}_ci95"] = mean_ci95(per_run[key])
    per_step = bits / (U * (steps + 1))
    out["overhead_bits_per_uav_step"], out["overhead_bits_per_uav_step_ci95"] = mean_ci95(
        per_step[0]
    )
    out["overhead_wire_bits_per_uav_step"], _ = mean_ci95(per_step[1])
    out["overhead_payload_bits"], _ = mean_ci95(bits[0])
    out["overhead_wire_bits"], _ = mean_ci95(bits[1])
    out["per_run_energy_efficiency"] = [
        float(v) for v in per_run["energy_efficiency_bits_per_joule"]
    ]
    # every metric run by run, in run-seed order: what paired comparisons across cells need
    out["per_run"] = {key: [float(v) for v in per_run[key]] for key in METRIC_KEYS}
    out["wall_s"] = wall
    out["run_steps_per_second"] = runs * steps / wall if wall > 0 else float("inf")
    return out
