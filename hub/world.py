"""The simulated world for R independent runs at once (docs/MODEL.md, World).

One step, in this order:
1. kinematics: desired displacements are executed or rejected (hub/kinematics.py: box, step
   norm, d_col against other alive UAVs, resolved in id order); dead UAVs stay put.
2. energy: e = dt P(V_xy) + m g max(dz, 0) for the executed displacement (hub/energy.py;
   paper-eq5: dt P(|d| / dt)); dead UAVs spend 0.
3. battery: a UAV whose cumulative energy reaches battery_j dies in this step; it neither
   serves nor interferes in this step's channel, and stays dead for the rest of the episode.
4. users move (hub/mobility.py).
5. channel: SINR, association, rates, and the interference-free connectivity
   (hub/channel.py); connectivity scores C_j and per-UAV rates.
6. neighbours: ANR lists (hub/neighbours.py) and the neighbourhood score.
7. metrics: episode sums (hub/metrics.py).

reset() starts an episode: batteries full, UAVs uniform in the area at the initial altitude,
at least d_col apart (sequential rejection sampling, in id order), users placed, channel
computed. Its `energy` is dt * P(0), as if the UAV had hovered the step before, so the first
reward's energy term is defined; that virtual step is not added to energy_used or the metrics.

Every random number is a pure function of (run seed, episode, stream, step, index)
(hub/rng.py), so a batch of R runs equals R single-run worlds with the same seeds, bit for bit.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from skycell.hub import channel as ch
from skycell.hub.config import WorldConfig
from skycell.hub.energy import StepEnergy, propulsion_power
from skycell.hub.kinematics import MoveLimits, resolve_moves
from skycell.hub.metrics import EpisodeMetrics, jain
from skycell.hub.mobility import MODELS, Mobility
from skycell.hub.neighbours import neighbour_lists, neighbourhood_score
from skycell.hub.placement import place_group
from skycell.hub.rng import RunRNG

# Stream ids: one per purpose (x 1024 for user groups), so draws never share a counter.
STREAM_UAV_START = 1
STREAM_PLACE = 1 << 10
STREAM_MOVE = 2 << 10
STREAM_LOS = 3 << 10
UAV_START_TRIES = 64
MOBILITY_SHARD_MIN = 1 << 16  # runs x mobile users from which mobility runs on threads

_MOVE_TABLES: dict[tuple[float, float], np.ndarray] = {}

PHASES = ("kinematics", "energy", "mobility", "channel", "neighbours", "metrics")


@dataclass
class StepInfo:
    """What the world says after a reset or a step; every array has a leading axis of R runs."""

    step: int
    pos: np.ndarray  # (R, U, 3) m
    alive: np.ndarray  # (R, U) bool
    executed: np.ndarray  # (R, U) bool
    score: np.ndarray  # (R, U) users connected to j (C_j)
    score_free: np.ndarray  # (R, U) the same, interference-free
    energy: np.ndarray  # (R, U) J this step
    energy_used: np.ndarray  # (R, U) J this episode
    energy_left: np.ndarray  # (R, U) J
    rate: np.ndarray  # (R, U) bit/s served by j
    serving: np.ndarray  # (R, N) serving UAV or -1
    user_pos: np.ndarray  # (R, N, 2) m
    neighbours: np.ndarray  # (R, U, K) ids, -1 padded, nearest first
    neighbour_dist: np.ndarray  # (R, U, K) m, inf padded
    neighbourhood_score: np.ndarray  # (R, U) own + neighbours' scores
    died: np.ndarray  # (R, U) bool, died in this step
    coverage: np.ndarray  # (R,) fraction of users connected in this step
    fairness_free: np.ndarray  # (R,) Jain over users of interference-free coverage so far
    sinr: np.ndarray = field(repr=False, default=None)  # (R, N) linear SINR of the serving link


class World:
    """R independent runs of the world; run r is driven only by seeds[r]."""

    def __init__(
        self,
        cfg: WorldConfig,
        seeds: Sequence[int],
        base_dir: str | Path | None = None,
    ):
        # The world is numpy on the CPU, with no device to choose: its bit-for-bit guarantees
        # rest on numpy's float32 functions (docs/BENCHMARKS.md, "Channel choices", times a
        # torch version of the channel's core against it); a GPU learner converts the arrays
        # it needs.
        cfg.validate()
        for g in cfg.users:
            g.validate()
        self.cfg = cfg
        self.seeds = [int(s) for s in seeds]
        if not self.seeds:
            raise ValueError("seeds must name at least one run")
        self.R, self.U, self.N = len(self.seeds), cfg.uavs.count, cfg.n_users
        self.K = cfg.comms.max_neighbours
        self.base_dir = Path(base_dir) if base_dir is not None else None
        self.rng = RunRNG(self.seeds)
        self.consts = ch.ChannelConstants.from_config(cfg.channel)
        self.hover_energy = cfg.dt * float(propulsion_power(0.0, cfg.energy))
        self.battery_j = cfg.uavs.battery_j
        self.metrics = EpisodeMetrics(self.R, self.U, self.N)
        self.episode = -1
        self.t = 0
        # Seconds per phase, summed over steps, only while `profile` is true (a clock read per
        # phase costs about 1 us, a noticeable share of a small step).
        self.profile = False
        self.timings = dict.fromkeys(PHASES, 0.0)
        self._step_energy = StepEnergy(cfg.dt, cfg.energy)
        self._limits = MoveLimits.from_config(cfg)
        # the neighbour lists bound the nearest pair when every pair that could be
        # contested is within range (see _observe)
        self._lists_bound_separation = self.K > 0 and cfg.comms.range_m >= self._limits.clear
        self._all_alive = True
        self._min_separation = 0.0  # see _observe
        # Mobility runs in shards of runs, each with the RNG of its runs' seeds (the same
        # numbers: they depend on the run's seed only), on threads for big batches.
        mobile = sum(g.count for g in cfg.users if g.mobility != "static")
        n_shards = ch.THREADS if self.R >= 2 and self.R * mobile >= MOBILITY_SHARD_MIN else 1
        bounds = [self.R * i // n_shards for i in range(n_shards + 1)]
        self._shards = [
            (r0, r1, self.rng if n_shards == 1 else RunRNG(self.seeds[r0:r1]))
            for r0, r1 in zip(bounds[:-1], bounds[1:], strict=True)
        ]
        self._slices: list[tuple[slice, list[Mobility]]] = []
        a = 0
        for gi, g in enumerate(cfg.users):
            models = [
                MODELS[g.mobility](cfg.area, cfg.mobility, cfg.dt, STREAM_MOVE + gi)
                for _ in self._shards
            ]
            self._slices.append((slice(a, a + g.count), models))
            a += g.count
        self._any_mobile = any(m[0].moves for _, m in self._slices)
        self.info: StepInfo | None = None

    # ------------------------------------------------------------------ actions
    @staticmethod
    def discrete_moves(index: np.ndarray, cfg: WorldConfig) -> np.ndarray:
        """(R, U, 3) displacements of the 7 actions (docs/MODEL.md, Kinematics):
        0 +x, 1 -x, 2 +y, 3 -y, 4 +z, 5 -z, 6 hover."""
        idx = np.asarray(index)
        if idx.size and (idx.min() < 0 or idx.max() > 6):
            raise ValueError("discrete action indices must be 0..6")
        return World.action_table(cfg)[idx]

    @staticmethod
    def action_table(cfg: WorldConfig) -> np.ndarray:
        """The (7, 3) displacements of the discrete actions, one array per (xs, zs)."""
        xs, zs = cfg.uavs.xy_step, cfg.uavs.z_step
        table = _MOVE_TABLES.get((xs, zs))
        if table is None:
            table = _MOVE_TABLES[(xs, zs)] = np.array(
                [
                    [xs, 0, 0],
                    [-xs, 0, 0],
                    [0, xs, 0],
                    [0, -xs, 0],
                    [0, 0, zs],
                    [0, 0, -zs],
                    [0, 0, 0],
                ],
                dtype=np.float64,
            )
        return table

    # ------------------------------------------------------------------ episode
    def reset(self) -> StepInfo:
        """Start the next episode of every run: UAVs at their start positions with full
        batteries, users placed anew (each group by its placement, drawn from the run's own
        seed and the episode number, so run r's episode e is the same in any batch). Returns
        the StepInfo of step 0: positions, the channel and scores before anyone has moved,
        zero energy this step. Call it before the first `step`, and again after the last."""
        self.episode += 1
        self.t = 0
        cfg, R, U, N = self.cfg, self.R, self.U, self.N
        self.pos = self._start_positions()
        self.alive = np.ones((R, U), dtype=bool)
        self._all_alive = True
        self.energy_used = np.zeros((R, U))
        self._used_bound = 0.0  # see step
        self.user_xy = np.zeros((R, N, 2))
        for gi, ((sl, models), g) in enumerate(zip(self._slices, cfg.users, strict=True)):
            xy = place_group(g, cfg.area, self.rng, self.episode, STREAM_PLACE + gi, self.base_dir)
            self.user_xy[:, sl] = xy
            for (r0, r1, rng), model in zip(self._shards, models, strict=True):
                model.reset(xy[r0:r1, :, 0], xy[r0:r1, :, 1], rng, self.episode)
        # the users' side of the channel's distance product, kept up to date by step(): the
        # static groups' columns are computed once an episode
        self._cols = ch.user_columns(self.user_xy)
        self.metrics.reset()
        energy = np.full((R, U), self.hover_energy)
        executed = np.ones((R, U), dtype=bool)
        died = np.zeros((R, U), dtype=bool)
        info = self._observe(energy, executed, died, accumulate=False)
        return info

    def _start_positions(self) -> np.ndarray:
        """Uniform at the initial altitude, each >= d_col (horizontally, same altitude) from
        those placed before it: the first of UAV_START_TRIES candidates that fits."""
        cfg, R, U = self.cfg, self.R, self.U
        a, d2col = cfg.area, cfg.uavs.d_col**2
        xy = np.zeros((R, U, 2))
        for j in range(U):
            placed = np.zeros(R, dtype=bool)
            for attempt in range(1000):
                u = self.rng.uniform(
                    self.episode, STREAM_UAV_START, j * 1000 + attempt, 2 * UAV_START_TRIES
                ).reshape(R, UAV_START_TRIES, 2)
                cand = u * np.array([a.width, a.height])
                if j:
                    diff = cand[:, :, None, :] - xy[:, None, :j, :]
                    fits = (np.einsum("rcjk,rcjk->rcj", diff, diff) >= d2col).all(axis=2)
                else:
                    fits = np.ones((R, UAV_START_TRIES), dtype=bool)
                first = fits.argmax(axis=1)
                ok = fits.any(axis=1) & ~placed
                xy[ok, j] = cand[ok, first[ok]]
                placed |= ok
                if placed.all():
                    break
            else:
                raise ValueError(
                    f"cannot place {U} UAVs {cfg.uavs.d_col} m apart in the area (uavs.count)"
                )
        z = np.full((R, U, 1), cfg.uavs.initial_altitude)
        return np.concatenate([xy, z], axis=2)

    def set_positions(
        self, uav_pos: np.ndarray | None = None, user_pos: np.ndarray | None = None
    ) -> StepInfo:
        """Put UAVs (R, U, 3) and/or users (R, N, 2) somewhere and re-observe without a step:
        for scripted scenarios and hand-checked tests. UAV spacing is the caller's business;
        mobility state (waypoints, headings) is kept."""
        if self.info is None:
            self.reset()
        if uav_pos is not None:
            self.pos = np.array(np.broadcast_to(uav_pos, (self.R, self.U, 3)), dtype=np.float64)
        if user_pos is not None:
            xy = np.broadcast_to(np.asarray(user_pos, dtype=np.float64), (self.R, self.N, 2))
            self.user_xy = xy.copy()
            ch.user_columns(self.user_xy, self._cols)
            for sl, models in self._slices:
                for (r0, r1, _), model in zip(self._shards, models, strict=True):
                    model.set_xy(xy[r0:r1, sl])
        info = self.info
        return self._observe(info.energy, info.executed, info.died, accumulate=False)

    # ------------------------------------------------------------------ step
    def step_discrete(self, index: np.ndarray) -> StepInfo:
        """step(discrete_moves(index)), the same result bit for bit, with each action's
        energy looked up instead of computed (the swarm's path for DDQN agents, and the
        PettingZoo adapter's)."""
        idx = np.asarray(index)
        return self._step(World.discrete_moves(idx, self.cfg), idx)

    def step(self, moves: np.ndarray) -> StepInfo:
        """Advance every run by one step. `moves` (R, U, 3) are the desired displacements in
        metres (x, y, z). A move that would leave the area or the altitude band, be longer
        than the largest step, or come within d_col of another UAV is not executed: that UAV
        hovers (StepInfo.executed says which moved; docs/MODEL.md, kinematics). Each UAV pays
        the propulsion energy of what it did, users move by their mobility models, the channel
        and the association are computed anew, and UAVs whose battery is spent die
        (StepInfo.died). Returns the StepInfo after the step."""
        return self._step(np.asarray(moves, dtype=np.float64), None)

    def _step(self, moves: np.ndarray, index: np.ndarray | None) -> StepInfo:
        if self.info is None:
            raise RuntimeError("call reset() before step()")
        cfg, prof = self.cfg, self.profile
        if prof:
            t0 = time.perf_counter()
        new_pos, executed = resolve_moves(
            self.pos, moves, self.alive, cfg, self._all_alive, self._min_separation, self._limits
        )
        self.pos = new_pos
        if prof:
            t1 = time.perf_counter()
        # a move not executed costs a hover (a rejected NaN move too)
        if index is None:
            energy, emax = self._step_energy(moves, executed)
        else:
            energy, emax = self._step_energy.discrete(index, executed, World.action_table(cfg))
        if not self._all_alive:
            energy = np.where(self.alive, energy, 0.0)
        used = self.energy_used = self.energy_used + energy
        # every UAV's energy so far is at most the sum of the steps' maxima (rounding is
        # monotone), so while that sum is below the budget nobody can have run out
        self._used_bound += emax
        if self._all_alive and (
            self._used_bound < self.battery_j or np.maximum.reduce(used, None) < self.battery_j
        ):
            died = np.zeros(used.shape, dtype=bool)
            any_died = False
        else:
            died = used >= self.battery_j
            if not self._all_alive:
                died &= self.alive
            any_died = bool(died.any())
        if any_died:
            self.alive = self.alive & ~died
            self._all_alive = False
        if prof:
            t2 = time.perf_counter()
        self.t += 1
        if self._any_mobile:
            if len(self._shards) == 1:
                self._move_shard(0)
            else:  # shards write disjoint rows of the columns
                list(ch.pool().map(self._move_shard, range(len(self._shards))))
            # a fresh array each step, so a StepInfo can keep it without a copy (C-ordered:
            # a planar view would save the world a microsecond and cost the recorder's cast
            # to float32 more)
            self.user_xy = self._cols[:, :2].transpose(0, 2, 1).copy()
        if prof:
            t3 = time.perf_counter()
            tm = self.timings
            tm["kinematics"] += t1 - t0
            tm["energy"] += t2 - t1
            tm["mobility"] += t3 - t2
        return self._observe(energy, executed, died, accumulate=True, any_died=any_died)

    def _move_shard(self, i: int) -> None:
        r0, r1, rng = self._shards[i]
        cols = self._cols
        for sl, models in self._slices:
            model = models[i]
            if model.moves:
                model.step(rng, self.episode, self.t)
                ch.set_user_columns(cols[r0:r1, :, sl], model.p)

    def _observe(
        self,
        energy: np.ndarray,
        executed: np.ndarray,
        died: np.ndarray,
        accumulate: bool,
        any_died: bool = True,
    ) -> StepInfo:
        cfg, prof = self.cfg, self.profile
        if prof:
            t0 = time.perf_counter()
        los_u = self._los_uniforms() if self.consts.sample_los else None
        res = ch.compute_channel(
            self.user_xy, self.pos, self.alive, self.consts, self._all_alive, self._cols, los_u
        )
        score, score_free, rate = res.score, res.score_free, res.uav_rate
        if prof:
            t1 = time.perf_counter()
        nb, nd = neighbour_lists(
            self.pos, self.alive, cfg.comms.range_m, self.K, None, self._all_alive
        )
        nscore = neighbourhood_score(score, nb)
        # the nearest alive pair of any run, when the lists tell (every pair beyond range_m
        # is further apart): lets the next step's kinematics skip its contest check
        if self._lists_bound_separation:
            self._min_separation = float(np.minimum.reduce(nd[..., 0], None))
        else:
            self._min_separation = 0.0
        if prof:
            t2 = time.perf_counter()
        connected = res.connected if res.connected is not None else res.serving >= 0
        if accumulate:
            coverage = self.metrics.update(
                rate,
                energy,
                connected,
                score,
                self.alive,
                died,
                cfg.dt,
                all_alive=self._all_alive,
                any_died=any_died,
                n_connected=res.n_connected,
                free=res.free_connected,
                flags=res.flags,
                n_free=res.n_free,
            )
            fairness_free = self.metrics.fairness_free()
        else:
            coverage = connected.mean(axis=1)
            fairness_free = jain(res.free_connected.astype(np.float64))
        if prof:
            t3 = time.perf_counter()
            tm = self.timings
            tm["channel"] += t1 - t0
            tm["neighbours"] += t2 - t1
            tm["metrics"] += t3 - t2
        used = self.energy_used
        left = self.battery_j - used
        np.maximum(left, 0.0, out=left)
        self.info = StepInfo(
            step=self.t,
            pos=self.pos.copy(),
            alive=self.alive.copy(),
            executed=executed,
            score=score,
            score_free=score_free,
            energy=energy,
            energy_used=used.copy(),
            energy_left=left,
            rate=rate,
            serving=res.serving,
            user_pos=self.user_xy,
            neighbours=nb,
            neighbour_dist=nd,
            neighbourhood_score=nscore,
            died=died,
            coverage=coverage,
            fairness_free=fairness_free,
            sinr=res.sinr,
        )
        return self.info

    def _los_uniforms(self) -> np.ndarray:
        """(R, U, N) float32 uniforms of this step, one per link (channel.sample_los), two
        from each counter-based hash: a pure function of (run seed, episode, step, link)."""
        R, U, N = self.R, self.U, self.N
        half = (U * N + 1) // 2
        u1, u2 = self.rng.uniform_pair(self.episode, STREAM_LOS, self.t, half)
        u = np.concatenate((u1, u2), axis=1)[:, : U * N].astype(np.float32)
        return u.reshape(R, U, N)

    def episode_summary(self) -> dict[str, np.ndarray]:
        """Per-run figures of the episode so far (docs/MODEL.md, Evaluation), each an (R,) array."""
        return self.metrics.summary()
