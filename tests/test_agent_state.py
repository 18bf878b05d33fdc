"""State builders (docs/MODEL.md: State and reward, MAD-DDQN, MADDPG): layout, padding, ordering,
batched == per-message."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skycell.agent.config import StateConfig
from skycell.agent.state import (
    cmad_state,
    cmad_state_batch,
    cmad_state_size,
    mad_state,
    mad_state_batch,
    maddpg_joint_obs,
    maddpg_obs,
    maddpg_obs_batch,
    maddpg_obs_size,
)
from skycell.protocol.messages import Observation, Telemetry

CFG = StateConfig(neighbours="distance")  # the paper's layout
BEARING = StateConfig()  # the default: distances, then where the neighbours are


def obs(agent=0, pos=(500.0, 250.0, 100.0), score=40, energy=168.48, neighbours=(), step=3,
        episode=0, n_users=400, **kw) -> Observation:  # fmt: skip
    base = dict(
        episode=episode, step=step, agent=agent, pos=pos, score=score, energy=energy,
        energy_used=1000.0, energy_left=1.0e6, alive=True, executed=True,
        neighbours=tuple(neighbours), audience=tuple(neighbours), neighbourhood_score=0,
        score_free=0, fairness_free=0.0, n_users=n_users, done=False,
    )  # fmt: skip
    base.update(kw)
    return Observation(**base)


def tel(sender, pos, score=10, energy=150.0, step=3, episode=0, **kw) -> Telemetry:
    return Telemetry(sender=sender, episode=episode, step=step, pos=pos, score=score,
                     energy=energy, **kw)  # fmt: skip


def test_sizes():
    assert cmad_state_size(6) == 23 and cmad_state_size(6, bearing=True) == 35
    assert BEARING.bearing and not CFG.bearing
    assert mad_state(obs(), CFG).shape == (5,)
    assert maddpg_obs_size(8) == 39


def test_cmad_layout_ordering_and_padding():
    o = obs(pos=(500.0, 250.0, 100.0), score=40, energy=168.48, neighbours=(3, 1, 2))
    inbox = {
        1: tel(1, (500.0, 250.0 + 300.0, 100.0), score=20, energy=100.0),  # 300 m
        2: tel(2, (500.0, 250.0, 100.0 + 100.0), score=30, energy=120.0),  # 100 m (climb)
        3: tel(3, (500.0 + 120.0, 250.0 + 160.0, 100.0), score=5, energy=170.0),  # 200 m
    }
    s = cmad_state(o, inbox, CFG)
    assert s.dtype == np.float32 and s.shape == (23,)
    own = [0.5, 0.25, 50.0 / 250.0, 40 / 400, 168.48 / 1738.08]
    np.testing.assert_allclose(s[:5], own, rtol=1e-6)
    # nearest first by the receiver's own 3D distances, not the hub's order (3, 1, 2)
    np.testing.assert_allclose(s[5:11], [0.2, 0.4, 0.6, 1, 1, 1], rtol=1e-6)
    np.testing.assert_allclose(s[11:17], [30 / 400, 5 / 400, 20 / 400, 0, 0, 0], rtol=1e-6)
    np.testing.assert_allclose(s[17:23], [120 / 1738.08, 170 / 1738.08, 100 / 1738.08, 0, 0, 0],
                               rtol=1e-6)  # fmt: skip


def test_cmad_bearing_layout_adds_where_the_neighbours_are():
    o = obs(pos=(500.0, 250.0, 100.0), score=40, energy=168.48, neighbours=(3, 1, 2))
    inbox = {
        1: tel(1, (500.0, 250.0 + 300.0, 100.0), score=20, energy=100.0),  # 300 m north
        2: tel(2, (500.0, 250.0, 100.0 + 100.0), score=30, energy=120.0),  # 100 m above
        3: tel(3, (500.0 - 120.0, 250.0 - 160.0, 100.0), score=5, energy=170.0),  # 200 m SW
    }
    s = cmad_state(o, inbox, BEARING)
    assert s.dtype == np.float32 and s.shape == (35,)
    assert s[:23].tobytes() == cmad_state(o, inbox, CFG).tobytes()  # the paper's part, as is
    # nearest first (2, 3, 1), as the distances: x offsets, then y offsets, over R_c
    np.testing.assert_allclose(s[23:29], [0, -120 / 500, 0, 0, 0, 0], rtol=1e-6, atol=0)
    np.testing.assert_allclose(s[29:35], [0, -160 / 500, 300 / 500, 0, 0, 0], rtol=1e-6, atol=0)
    # the same distances on the other side give other offsets: the direction is seen
    mirror = {j: tel(j, (1000.0 - t.pos[0], 500.0 - t.pos[1], t.pos[2]), score=t.score,
                     energy=t.energy) for j, t in inbox.items()}  # fmt: skip
    m = cmad_state(o, mirror, BEARING)
    assert m[:23].tobytes() == s[:23].tobytes() and not np.array_equal(m[23:], s[23:])
    np.testing.assert_allclose(m[23:], -s[23:], rtol=1e-6)


def test_cmad_missing_and_stale_neighbours_are_padding():
    o = obs(neighbours=(1, 2, 3))
    inbox = {
        1: tel(1, (600.0, 250.0, 100.0), score=9),
        2: tel(2, (700.0, 250.0, 100.0), step=2),  # last step's message: stale
        4: tel(4, (510.0, 250.0, 100.0)),  # not a listed neighbour
    }  # 3 missed the deadline
    s = cmad_state(o, inbox, CFG)
    np.testing.assert_allclose(s[5:11], [0.2, 1, 1, 1, 1, 1], rtol=1e-6)
    np.testing.assert_allclose(s[11:17], [9 / 400, 0, 0, 0, 0, 0], rtol=1e-6)
    assert s[18:23].tolist() == [0.0] * 5
    empty = cmad_state(obs(), {}, CFG)
    assert empty[5:11].tolist() == [1.0] * 6 and empty[11:].tolist() == [0.0] * 12
    empty = cmad_state(obs(), {}, BEARING)
    assert empty[5:11].tolist() == [1.0] * 6 and empty[11:].tolist() == [0.0] * 24


def test_cmad_keeps_only_k_nearest():
    cfg = StateConfig(max_neighbours=2, neighbours="distance")
    o = obs(pos=(0.0, 0.0, 100.0), neighbours=(1, 2, 3))
    inbox = {k: tel(k, (100.0 * k, 0.0, 100.0), score=k) for k in (3, 2, 1)}
    s = cmad_state(o, inbox, cfg)
    assert s.shape == (11,)
    np.testing.assert_allclose(s[5:7], [0.2, 0.4], rtol=1e-6)
    np.testing.assert_allclose(s[7:9], [1 / 400, 2 / 400], rtol=1e-6)


def test_mad_state_has_no_neighbour_information():
    o = obs(neighbours=(1,))
    a = mad_state(o, CFG)
    cm = cmad_state(o, {1: tel(1, (600.0, 250.0, 100.0))}, CFG)
    np.testing.assert_array_equal(a, cm[:5])
    # the same own sensing with any neighbourhood gives the same state
    np.testing.assert_array_equal(a, mad_state(obs(neighbours=(1, 2, 3, 4)), CFG))


def test_maddpg_obs_layout():
    o = obs(agent=1, pos=(100.0, 200.0, 100.0), score=8, energy=150.0, neighbours=(0, 2))
    inbox = {0: tel(0, (300.0, 400.0, 100.0), score=4, energy=120.0)}  # 2 missing
    x = maddpg_obs(o, inbox, 3, CFG)
    assert x.shape == (maddpg_obs_size(3),)
    expected = [
        0.1,
        0.2,
        150 / 1738.08,
        8 / 400,
        0.3,
        0.4,
        120 / 1738.08,
        4 / 400,
        1,
        0,
        0,
        0,
        0,
        0,
    ]
    np.testing.assert_allclose(x, expected, rtol=1e-6)
    joint = maddpg_joint_obs(o, inbox, 3, CFG)
    np.testing.assert_array_equal(joint[1], x)
    # agent 0's view rebuilt from the same table: own first, then 1 (present), 2 (missing)
    view0 = [0.3, 0.4, 120 / 1738.08, 4 / 400, 0.1, 0.2, 150 / 1738.08, 8 / 400]
    np.testing.assert_allclose(joint[0][:8], view0, rtol=1e-6)


# ------------------------------------------------------------------ batched == per-message


def _random_world(seed: int, r: int, u: int, k: int):
    rng = np.random.default_rng(seed)
    pos = np.stack(
        [rng.uniform(0, 1000, (r, u)), rng.uniform(0, 1000, (r, u)), rng.uniform(50, 300, (r, u))],
        axis=-1,
    )  # float64, not yet rounded: the builders round as the wire would
    if u > 2:  # an exact distance tie, so tie-breaking is exercised too
        pos[:, 1] = pos[:, 0] + [30.0, 0.0, 0.0]
        pos[:, 2] = pos[:, 0] - [30.0, 0.0, 0.0]
    score = rng.integers(0, 120, (r, u))
    energy = rng.uniform(100, 600, (r, u))
    nbr = np.full((r, u, k), -1)
    received = rng.random((r, u, k)) < 0.85
    for i in range(r):
        for j in range(u):
            d = np.linalg.norm(pos[i] - pos[i, j], axis=1)
            cand = [c for c in np.argsort(d, kind="stable") if c != j and d[c] <= 500][:k]
            nbr[i, j, : len(cand)] = cand
    return pos, score, energy, nbr, received


def _as_messages(pos, score, energy, nbr, received, i, j, n_users):
    f = lambda v: float(np.float32(v))  # noqa: E731 - what msgpack single floats give
    o = obs(agent=j, pos=tuple(f(v) for v in pos[i, j]), score=int(score[i, j]),
            energy=f(energy[i, j]), neighbours=tuple(int(c) for c in nbr[i, j] if c >= 0),
            n_users=n_users)  # fmt: skip
    inbox = {
        int(c): tel(int(c), tuple(f(v) for v in pos[i, c]), int(score[i, c]), f(energy[i, c]))
        for c, ok in zip(nbr[i, j], received[i, j], strict=True)
        if c >= 0 and ok
    }
    return o, inbox


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), u=st.integers(1, 9), k=st.integers(0, 6), b=st.booleans())
def test_cmad_batched_bit_identical(seed, u, k, b):
    cfg = StateConfig(max_neighbours=k, neighbours="bearing" if b else "distance")
    pos, score, energy, nbr, received = _random_world(seed, 3, u, k)
    batch = cmad_state_batch(pos, score, energy, nbr, 400, cfg, received=received)
    assert batch.shape == (3, u, 5 + (5 if b else 3) * k)
    for i in range(3):
        for j in range(u):
            o, inbox = _as_messages(pos, score, energy, nbr, received, i, j, 400)
            single = cmad_state(o, inbox, cfg)
            assert single.tobytes() == batch[i, j].tobytes()
            assert mad_state(o, cfg).tobytes() == batch[i, j, :5].tobytes()
    assert mad_state_batch(pos, score, energy, 400, cfg).tobytes() == batch[..., :5].tobytes()


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31), u=st.integers(2, 8))
def test_maddpg_batched_bit_identical(seed, u):
    pos, score, energy, _, _ = _random_world(seed, 2, u, 0)
    present = np.random.default_rng(seed).random((2, u)) < 0.8
    batch = maddpg_obs_batch(pos, score, energy, present, 400, CFG)
    for i in range(2):
        for j in range(u):
            if not present[i, j]:
                continue
            nbr = np.array([[[c for c in range(u) if c != j and present[i, c]] + [-1] * u]])
            everyone = np.full((1, u, u), -1)
            everyone[0, j] = nbr[0, 0, :u]
            o, inbox = _as_messages(pos[i : i + 1], score[i : i + 1], energy[i : i + 1],
                                    everyone, np.ones((1, u, u), bool), 0, j, 400)  # fmt: skip
            assert maddpg_obs(o, inbox, u, CFG).tobytes() == batch[i, j].tobytes()


def test_distance_uses_float32_rounded_positions():
    # 0.1 is not a float32: the batched path must round it as the wire does
    pos = np.array([[[0.1, 0.0, 100.0], [0.1 + 300.0, 0.0, 100.0]]])
    nbr = np.array([[[1], [0]]])
    b = cmad_state_batch(pos, np.zeros((1, 2)), np.zeros((1, 2)), nbr, 400, BEARING)
    assert b[0, 0, 5] == pytest.approx(300.0 / 500.0, rel=1e-6)
    assert math.isfinite(float(b.sum()))


# ------------------------------------------------------------------ scalar fast path == arrays

_coord = st.one_of(
    st.floats(-2000.0, 3000.0, allow_nan=False),
    st.sampled_from([0.0, -0.0, 0.1, 100.0, 500.0, 1e-40, 3.4e38, 1e39]),
)


@st.composite
def _cmad_case(draw):
    from skycell.agent.state import fresh_neighbours

    k = draw(st.integers(0, 7))
    cfg = StateConfig(
        width=draw(st.sampled_from([1000.0, 1.0, 333.3])),
        h_min=draw(st.sampled_from([50.0, 0.0])),
        range_m=draw(st.sampled_from([500.0, 0.1])),
        max_neighbours=k,
        e_ref=draw(st.sampled_from([176.35, 1.0])),
        neighbours=draw(st.sampled_from(["bearing", "distance"])),
    )
    m = draw(st.integers(0, 9))
    tie = draw(st.booleans())
    own = tuple(draw(_coord) for _ in range(3))
    ids = draw(st.permutations(list(range(1, m + 1))))
    inbox = {}
    for i in ids:
        pos = own if tie and i % 2 == 0 else tuple(draw(_coord) for _ in range(3))
        score, energy = draw(st.integers(0, 500)), draw(st.floats(0.0, 1e7))
        inbox[i] = tel(i, pos, score=score, energy=energy, step=draw(st.sampled_from([3, 3, 2])))
    o = obs(pos=own, score=draw(st.integers(0, 500)), energy=draw(st.floats(0.0, 1e7)),
            neighbours=tuple(ids) + draw(st.sampled_from([(), (99,)])),
            n_users=draw(st.sampled_from([400, 1, 0, 7])))  # fmt: skip
    return o, inbox, cfg, fresh_neighbours(o, inbox)


@settings(max_examples=400, deadline=None)
@given(case=_cmad_case())
def test_cmad_scalar_path_bit_identical_to_array_core(case):
    from skycell.agent.state import _cmad_state_numpy, _cmad_state_scalar

    o, inbox, cfg, tels = case
    with np.errstate(all="ignore"):
        ref = _cmad_state_numpy(o, tels, cfg)
        fast = _cmad_state_scalar(o, tels, cfg)
        got = cmad_state(o, inbox, cfg)
        own = np.float32(o.pos).astype(np.float64)
        nan_dist = any(
            np.isnan(np.sum((own - np.float32(t.pos).astype(np.float64)) ** 2)) for t in tels
        )
    assert got.dtype == np.float32 and got.tobytes() == ref.tobytes()
    if fast is not None:
        assert fast.dtype == np.float32 and fast.tobytes() == ref.tobytes()
    else:  # only a zero divisor or a NaN distance may leave the fast path
        assert nan_dist or o.n_users == 0


def test_cmad_scalar_path_is_taken_for_wire_messages():
    from skycell.agent.state import _cmad_state_scalar, fresh_neighbours

    o = obs(pos=(500.0, 250.0, 100.0), neighbours=(3, 1))
    inbox = {1: tel(1, (510.0, 250.0, 100.0)), 3: tel(3, (500.0, 260.0, 90.0))}
    assert _cmad_state_scalar(o, fresh_neighbours(o, inbox), CFG) is not None
    assert _cmad_state_scalar(o, fresh_neighbours(o, inbox), BEARING) is not None
    # an int where the wire has floats: the array path, same answer
    o2 = obs(pos=(500, 250, 100), neighbours=(3, 1))
    assert _cmad_state_scalar(o2, fresh_neighbours(o2, inbox), CFG) is None
    assert cmad_state(o2, inbox, CFG).tobytes() == cmad_state(o, inbox, CFG).tobytes()
