"""Kinematics invariants (docs/MODEL.md, Kinematics) over random action sequences."""

from __future__ import annotations

import numpy as np
from _world_helpers import small_cfg
from hypothesis import given, settings
from hypothesis import strategies as st

from skycell.hub.kinematics import _sequential, box_ok, resolve_moves
from skycell.hub.world import World


def crowded_cfg(uavs: int):
    cfg = small_cfg(uavs=uavs, users=4)
    cfg.area.width = cfg.area.height = 120.0
    cfg.area.h_min, cfg.area.h_max = 50.0, 90.0
    cfg.uavs.initial_altitude = 70.0
    return cfg


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32),
    uavs=st.integers(2, 7),
    steps=st.lists(
        st.tuples(
            st.lists(st.integers(0, 6), min_size=7, max_size=7),
            st.lists(st.floats(-30, 30), min_size=3, max_size=3),
        ),
        min_size=1,
        max_size=12,
    ),
)
def test_invariants(seed, uavs, steps):
    cfg = crowded_cfg(uavs)
    R = 3
    w = World(cfg, [seed, seed + 1, seed + 2])
    info = w.reset()
    iu = np.triu_indices(uavs, 1)
    for acts, free in steps:
        idx = np.array(acts[:uavs])[None].repeat(R, 0)
        moves = World.discrete_moves(idx, cfg)
        moves[:, 0] = free  # one UAV tries an arbitrary move (sometimes too long)
        before = info.pos
        info = w.step(moves)
        assert box_ok(info.pos, cfg).all()
        d = np.linalg.norm(info.pos[:, :, None] - info.pos[:, None], axis=-1)[:, iu[0], iu[1]]
        assert (d >= cfg.uavs.d_col - 1e-9).all()
        ex = info.executed
        np.testing.assert_array_equal(info.pos[~ex], before[~ex])
        np.testing.assert_allclose(info.pos[ex], (before + moves)[ex])
        too_long = np.linalg.norm(moves, axis=-1) > 20.0 + 1e-9
        assert not (ex & too_long).any()


def test_rejections_reported():
    cfg = small_cfg(uavs=2, users=1)
    w = World(cfg, [0])
    w.reset()
    w.set_positions(np.array([[[0.0, 500.0, 50.0], [30.0, 500.0, 100.0]]]))
    # UAV 0: -x leaves the area; UAV 1: -z is fine
    info = w.step(World.discrete_moves(np.array([[1, 5]]), cfg))
    np.testing.assert_array_equal(info.executed[0], [False, True])
    # UAV 0 -z leaves h_min; UAV 1 -x to (10, 500, 90) is 41 m from UAV 0: fine
    info = w.step(World.discrete_moves(np.array([[5, 1]]), cfg))
    np.testing.assert_array_equal(info.executed[0], [False, True])
    w.set_positions(np.array([[[100.0, 500.0, 100.0], [140.0, 500.0, 100.0]]]))
    # both move towards each other: UAV 0 goes first (to 120), then UAV 1's target (120) is
    # checked against UAV 0's final position: rejected
    info = w.step(World.discrete_moves(np.array([[0, 1]]), cfg))
    np.testing.assert_array_equal(info.executed[0], [True, False])
    np.testing.assert_allclose(info.pos[0, :, 0], [120.0, 140.0])
    # id order matters the other way too: UAV 1 moving away first is checked against UAV 0's
    # *current* position, UAV 0 then against UAV 1's final one
    w.set_positions(np.array([[[100.0, 500.0, 100.0], [125.0, 500.0, 100.0]]]))
    info = w.step(World.discrete_moves(np.array([[0, 0]]), cfg))
    np.testing.assert_array_equal(info.executed[0], [False, True])


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32), uavs=st.integers(2, 8))
def test_fast_path_equals_sequential_rule(seed, uavs):
    cfg = crowded_cfg(uavs)
    w = World(cfg, [seed])
    info = w.reset()
    rng = np.random.default_rng(seed)
    alive = rng.random((1, uavs)) < 0.8
    moves = rng.uniform(-20, 20, (1, uavs, 3))
    new, ex = resolve_moves(info.pos, moves, alive, cfg)
    target = info.pos + moves
    ok = alive & box_ok(target, cfg) & (np.linalg.norm(moves, axis=-1) <= 20 + 1e-9)
    ref_pos, ref_ex = _sequential(info.pos, target, ok, alive, cfg.uavs.d_col**2)
    np.testing.assert_array_equal(new, ref_pos)
    np.testing.assert_array_equal(ex, ref_ex)


def test_separation_shortcut_changes_nothing():
    """World.step skips the contest check while its UAVs are further apart than
    clear_separation (known from the neighbour lists); a world that never skips gives the
    same positions and executed flags, step for step, through crowded and sparse phases."""
    from skycell.hub.kinematics import clear_separation

    cfg = small_cfg(uavs=6, users=20)
    cfg.area.width = cfg.area.height = 300.0
    cfg.area.h_min, cfg.area.h_max = 50.0, 120.0
    cfg.uavs.initial_altitude = 80.0
    fast, full = World(cfg, [7, 8]), World(cfg, [7, 8])
    fast.reset(), full.reset()
    rng = np.random.default_rng(3)
    skipped = checked = 0
    for _ in range(300):
        moves = World.discrete_moves(rng.integers(0, 7, (2, 6)), cfg)
        if fast._min_separation > clear_separation(cfg):
            skipped += 1
        else:
            checked += 1
        full._min_separation = 0.0  # always the whole contest check
        a, b = fast.step(moves), full.step(moves)
        np.testing.assert_array_equal(a.pos, b.pos)
        np.testing.assert_array_equal(a.executed, b.executed)
    assert skipped > 20 and checked > 20, (skipped, checked)
