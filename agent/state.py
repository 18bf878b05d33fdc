"""State builders: what a learner sees, built only from its Observation and the Telemetry it got.

Three states (docs/MODEL.md: State and reward, MAD-DDQN, MADDPG):

- CMAD-DDQN, 5 + 3K numbers (23 with K = 6; `agent.state.neighbours = "distance"`, the
  paper's): own x/X, y/Y, (h - h_min)/(h_max - h_min), C/|users|, e/e_ref, then the K nearest
  *received* neighbours, nearest first, as K distances / R_c, K scores / |users|, K energies /
  e_ref; missing ones padded with 1, 0, 0. With `"bearing"` (the default), 5 + 5K numbers (35):
  the same, then K x offsets (x_j - x) / R_c and K y offsets (y_j - y) / R_c, padded with 0.
  A distance says how near a neighbour is, not which way: an agent that sees only distances
  cannot tell which of its moves takes it away from a crowd, and so cannot learn to spread
  (docs/MODEL.md, State and reward). The offsets are computed from the positions the
  telemetry already carries, so the messages and their overhead do not change.
- MAD-DDQN, the own 5 numbers only: no messages, so no neighbour information at all.
- MADDPG actor observation, 4 + 5 (U - 1) numbers: own x/X, y/Y, e/e_ref, C/|users|, then for
  every other UAV in id order x/X, y/Y, e/e_ref, C/|users|, present. `present` (1 or 0) is our
  addition: without it a missing UAV's zero padding reads as a UAV parked in the corner.

Distances are computed by the receiver from the senders' positions, in 3D (docs/MODEL.md, Neighbours
and telemetry); the hub's neighbour order is only a candidate order (ties in distance keep it). A
neighbour listed in the observation whose telemetry is absent, or is for another step, counts as
missing.

Every builder has a per-message form (one agent, used by the live swarm) and an array form
with any leading batch axes (used by the vectorised evaluator). Both round their float inputs
to float32 first: what goes over the wire is msgpack single floats, so the evaluator fed
float64 world state gets the very bits a live agent would. The MAD-DDQN and MADDPG per-message
forms call the array cores (`_own_core`, `_maddpg_core`) on arrays of one. CMAD-DDQN's, the
swarm's hot path, does not: `_cmad_state_scalar` repeats the array cores' operations in plain
Python floats, in the same order (numpy's call overhead on a few numbers cost more than the
arithmetic), and hands over to the array core wherever it could differ (a NaN distance, a zero
divisor, a value that is not a float); tests/test_agent_state.py holds the two bit for bit
equal. So there are two implementations of the CMAD state, kept equal by test, not one.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Mapping

import numpy as np

from skycell.agent.config import StateConfig
from skycell.protocol.messages import Observation, Telemetry

OWN_SIZE = 5


def cmad_state_size(max_neighbours: int = 6, bearing: bool = False) -> int:
    """CMAD-DDQN's state length: 23 for the paper's K = 6 distance form, 35 with bearings."""
    return OWN_SIZE + (5 if bearing else 3) * max_neighbours


MAD_STATE_SIZE = OWN_SIZE


def maddpg_obs_size(n_agents: int) -> int:
    return 4 + 5 * (n_agents - 1)


def _f32(x) -> np.ndarray:
    """float32 rounding (as on the wire), then float64 for the arithmetic."""
    return np.asarray(x, dtype=np.float32).astype(np.float64)


def is_fresh(obs: Observation, tel: Telemetry | None) -> bool:
    return tel is not None and tel.step == obs.step and tel.episode == obs.episode


# ---------------------------------------------------------------- numeric cores (arrays)


def _own_core(pos, score, energy, n_users, cfg: StateConfig) -> np.ndarray:
    """(..., 3), (...), (...), (...) -> (..., 5) float64."""
    pos = _f32(pos)
    energy = _f32(energy)
    score = np.asarray(score, dtype=np.float64)
    n_users = np.asarray(n_users, dtype=np.float64)
    return np.stack(
        [
            pos[..., 0] / cfg.width,
            pos[..., 1] / cfg.height,
            (pos[..., 2] - cfg.h_min) / (cfg.h_max - cfg.h_min),
            score / n_users,
            energy / cfg.e_ref,
        ],
        axis=-1,
    )


def _neighbour_core(own_pos, nb_pos, nb_score, nb_energy, nb_mask, n_users, cfg: StateConfig):
    """Candidates (..., M) -> (..., 3K) float64 (5K with bearings): the K nearest valid
    candidates by 3D distance (stable sort, so equal distances keep the candidates' order),
    padded."""
    k = cfg.max_neighbours
    own_pos = _f32(own_pos)
    nb_pos = _f32(nb_pos)
    nb_energy = _f32(nb_energy)
    nb_score = np.asarray(nb_score, dtype=np.float64)
    nb_mask = np.asarray(nb_mask, dtype=bool)
    m = nb_mask.shape[-1]
    if m < k:  # pad the candidate axis to at least K columns, all invalid
        pad = [(0, 0)] * (nb_mask.ndim - 1) + [(0, k - m)]
        nb_pos = np.pad(nb_pos, pad + [(0, 0)])
        nb_energy = np.pad(nb_energy, pad)
        nb_score = np.pad(nb_score, pad)
        nb_mask = np.pad(nb_mask, pad)
    d = own_pos[..., None, :] - nb_pos
    dist = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2])
    dist = np.where(nb_mask, dist, np.inf)
    order = np.argsort(dist, axis=-1, kind="stable")[..., :k]
    valid = np.take_along_axis(nb_mask, order, axis=-1)
    n_users = np.asarray(n_users, dtype=np.float64)[..., None]
    dist_k = np.take_along_axis(dist, order, axis=-1)
    score_k = np.take_along_axis(nb_score, order, axis=-1)
    energy_k = np.take_along_axis(nb_energy, order, axis=-1)
    blocks = [
        np.where(valid, dist_k / cfg.range_m, 1.0),
        np.where(valid, score_k / n_users, 0.0),
        np.where(valid, energy_k / cfg.e_ref, 0.0),
    ]
    if cfg.bearing:  # where each neighbour is: its offset from this UAV, x then y
        for axis in (0, 1):
            off = np.take_along_axis(nb_pos[..., axis] - own_pos[..., None, axis], order, axis=-1)
            blocks.append(np.where(valid, off / cfg.range_m, 0.0))
    return np.concatenate(blocks, axis=-1)


def _maddpg_core(pos, score, energy, present, n_users, cfg: StateConfig) -> np.ndarray:
    """A table of every UAV's telemetry (..., U, ...) -> every UAV's actor observation
    (..., U, 4 + 5 (U - 1)) float64. Row i is what agent i sees given this table."""
    pos = _f32(pos)
    energy = _f32(energy)
    score = np.asarray(score, dtype=np.float64)
    present = np.asarray(present, dtype=bool)
    n_users = np.asarray(n_users, dtype=np.float64)[..., None]
    feats = np.stack(
        [pos[..., 0] / cfg.width, pos[..., 1] / cfg.height, energy / cfg.e_ref, score / n_users],
        axis=-1,
    )  # (..., U, 4)
    u = feats.shape[-2]
    others = np.concatenate([feats, np.ones(feats.shape[:-1] + (1,))], axis=-1)
    others = np.where(present[..., None], others, 0.0)  # (..., U, 5)
    rows = []
    for i in range(u):
        idx = [k for k in range(u) if k != i]
        other = others[..., idx, :].reshape(others.shape[:-2] + (5 * (u - 1),))
        rows.append(np.concatenate([feats[..., i, :], other], axis=-1))
    return np.stack(rows, axis=-2)


# ---------------------------------------------------------------- per-message builders


def fresh_neighbours(obs: Observation, inbox: Mapping[int, Telemetry]) -> list[Telemetry]:
    """The listed neighbours whose telemetry for this very step arrived, in listed order."""
    out = []
    for j in obs.neighbours:
        tel = inbox.get(j)
        if j != obs.agent and is_fresh(obs, tel):
            out.append(tel)
    return out


def own_state(obs: Observation, cfg: StateConfig) -> np.ndarray:
    """MAD-DDQN's state: the 5 own numbers (float32)."""
    return _own_core(obs.pos, obs.score, obs.energy, obs.n_users, cfg).astype(np.float32)


mad_state = own_state


def cmad_state(obs: Observation, inbox: Mapping[int, Telemetry], cfg: StateConfig) -> np.ndarray:
    """CMAD-DDQN's state, 5 + 3K numbers, or 5 + 5K with bearings (float32)."""
    tels = fresh_neighbours(obs, inbox)
    out = _cmad_state_scalar(obs, tels, cfg)
    return out if out is not None else _cmad_state_numpy(obs, tels, cfg)


_sqrt = math.sqrt


def _cmad_state_scalar(obs: Observation, tels: list[Telemetry], cfg: StateConfig):
    """:func:`cmad_state` for one message in plain Python floats: the very operations of the
    array core (float32 rounding, then float64 arithmetic in the same order, a stable sort
    by distance, float32 at the end), without numpy's per-call overhead on arrays of a few
    numbers. None where it could differ from the array core (a NaN distance, a zero
    divisor, a value that is not a float): the caller then takes the array path."""
    try:
        px, py, pz = obs.pos
        raw = [px, py, pz, obs.energy]
        for t in tels:
            qx, qy, qz = t.pos
            raw += (qx, qy, qz, t.energy)
        for v in raw:
            if type(v) is not float:
                return None
        r = array("f", raw).tolist()  # float32 rounding, as on the wire
        n_users = float(obs.n_users)
        range_m = cfg.range_m
        e_ref = cfg.e_ref
        x, y, z = r[0], r[1], r[2]
        vals = [
            x / cfg.width,
            y / cfg.height,
            (z - cfg.h_min) / (cfg.h_max - cfg.h_min),
            float(obs.score) / n_users,
            r[3] / e_ref,
        ]
        k = cfg.max_neighbours
        m = len(tels)
        dist = []
        for i in range(m):
            b = 4 + 4 * i
            dx = x - r[b]
            dy = y - r[b + 1]
            dz = z - r[b + 2]
            d = _sqrt(dx * dx + dy * dy + dz * dz)
            if d != d:  # NaN: numpy's sort places it differently
                return None
            dist.append(d)
        order = sorted(range(m), key=dist.__getitem__)[:k]  # stable, as numpy's
        pad = k - len(order)
        vals.extend([dist[i] / range_m for i in order])
        vals.extend([1.0] * pad)
        vals.extend([float(tels[i].score) / n_users for i in order])
        vals.extend([0.0] * pad)
        vals.extend([r[7 + 4 * i] / e_ref for i in order])
        vals.extend([0.0] * pad)
        if cfg.bearing:
            vals.extend([(r[4 + 4 * i] - x) / range_m for i in order])
            vals.extend([0.0] * pad)
            vals.extend([(r[5 + 4 * i] - y) / range_m for i in order])
            vals.extend([0.0] * pad)
    except (ArithmeticError, TypeError, ValueError):
        return None
    return np.array(vals, dtype=np.float32)


def _cmad_state_numpy(obs: Observation, tels: list[Telemetry], cfg: StateConfig) -> np.ndarray:
    """The array-core form of :func:`cmad_state` (the reference the scalar path matches)."""
    m = len(tels)
    nb_pos = np.array([t.pos for t in tels], dtype=np.float64).reshape(m, 3)
    nb_score = np.array([t.score for t in tels], dtype=np.float64)
    nb_energy = np.array([t.energy for t in tels], dtype=np.float64)
    own = _own_core(obs.pos, obs.score, obs.energy, obs.n_users, cfg)
    nb = _neighbour_core(obs.pos, nb_pos, nb_score, nb_energy, np.ones(m, bool), obs.n_users, cfg)
    return np.concatenate([own, nb]).astype(np.float32)


def telemetry_table(
    obs: Observation, inbox: Mapping[int, Telemetry], n_agents: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every UAV's (pos, score, energy, present) as this agent knows them at this step: its
    own row from the observation, the others' from fresh telemetry, zeros where missing."""
    pos = np.zeros((n_agents, 3))
    score = np.zeros(n_agents)
    energy = np.zeros(n_agents)
    present = np.zeros(n_agents, dtype=bool)
    for k in range(n_agents):
        if k == obs.agent:
            p, s, e = obs.pos, obs.score, obs.energy
        else:
            tel = inbox.get(k)
            if not is_fresh(obs, tel):
                continue
            p, s, e = tel.pos, tel.score, tel.energy
        pos[k], score[k], energy[k], present[k] = p, s, e, True
    return pos, score, energy, present


def maddpg_joint_obs(
    obs: Observation, inbox: Mapping[int, Telemetry], n_agents: int, cfg: StateConfig
) -> np.ndarray:
    """Every agent's actor observation, (U, 4 + 5 (U - 1)) float32, reconstructed from global
    telemetry: each UAV's observation is a function of the same table, so agent i can build
    agent k's without k sending it (the critic's input: docs/MODEL.md, MADDPG)."""
    pos, score, energy, present = telemetry_table(obs, inbox, n_agents)
    return _maddpg_core(pos, score, energy, present, obs.n_users, cfg).astype(np.float32)


def maddpg_obs(
    obs: Observation, inbox: Mapping[int, Telemetry], n_agents: int, cfg: StateConfig
) -> np.ndarray:
    """This agent's MADDPG actor observation, 4 + 5 (U - 1) numbers (float32)."""
    return maddpg_joint_obs(obs, inbox, n_agents, cfg)[obs.agent]


# ---------------------------------------------------------------- batched builders


def own_state_batch(pos, score, energy, n_users, cfg: StateConfig) -> np.ndarray:
    """pos (..., U, 3), score/energy (..., U), n_users scalar or (...,) -> (..., U, 5)."""
    n = np.asarray(n_users, dtype=np.float64)
    n = np.broadcast_to(n[..., None] if n.ndim else n, np.shape(score))
    return _own_core(pos, score, energy, n, cfg).astype(np.float32)


mad_state_batch = own_state_batch


def cmad_state_batch(
    pos, score, energy, neighbours, n_users, cfg: StateConfig, received=None
) -> np.ndarray:
    """All agents of R runs at once: pos (R, U, 3), score/energy (R, U), `neighbours`
    (R, U, K') ids in the hub's order with -1 padding, optional `received` (R, U, K') bool
    (False: that telemetry missed the deadline) -> (R, U, 5 + 3K or 5 + 5K) float32,
    bit-identical to :func:`cmad_state` on the same (float32-rounded) values."""
    pos = np.asarray(pos)
    nbr = np.asarray(neighbours)
    r, u = nbr.shape[:2]
    mask = nbr >= 0
    if received is not None:
        mask &= np.asarray(received, dtype=bool)
    idx = np.where(mask, nbr, 0)
    run = np.arange(r)[:, None, None]
    n = np.asarray(n_users, dtype=np.float64)
    n = np.broadcast_to(n[..., None] if n.ndim else n, (r, u))
    own = _own_core(pos, score, energy, n, cfg)
    nb = _neighbour_core(
        pos,
        pos[run, idx],
        np.asarray(score)[run, idx],
        np.asarray(energy)[run, idx],
        mask,
        n,
        cfg,
    )
    return np.concatenate([own, nb], axis=-1).astype(np.float32)


def maddpg_obs_batch(pos, score, energy, present, n_users, cfg: StateConfig) -> np.ndarray:
    """pos (R, U, 3), score/energy/present (R, U) -> every agent's actor observation
    (R, U, 4 + 5 (U - 1)) float32 (a dead UAV: present False)."""
    n = np.asarray(n_users, dtype=np.float64)
    n = np.broadcast_to(n, np.shape(score)[:-1])
    return _maddpg_core(pos, score, energy, present, n, cfg).astype(np.float32)
