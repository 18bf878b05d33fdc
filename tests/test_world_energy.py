"""Propulsion power (docs/MODEL.md, Energy) and battery death."""

from __future__ import annotations

import numpy as np
import pytest
from _world_helpers import small_cfg

from skycell.hub.config import EnergyConfig
from skycell.hub.energy import propulsion_power, step_energy
from skycell.hub.world import World


@pytest.mark.parametrize(
    ("model", "speed", "watts"),
    [
        ("zeng2019", 0.0, 168.48),
        ("paper-eq5", 0.0, 168.48),
        ("zeng2019", 10.0, 125.78),
        ("zeng2019", 20.0, 176.35),
        ("paper-eq5", 10.0, 313.25),
        ("paper-eq5", 20.0, 598.72),
    ],
)
def test_power_values(model, speed, watts):
    assert float(propulsion_power(speed, EnergyConfig(model=model))) == pytest.approx(
        watts, abs=0.01
    )


@pytest.mark.parametrize(
    ("move", "joules"),
    [
        ((0.0, 0.0, 10.0), 1738.08),  # climb: dt P(0) + m g dh = 168.48 + 16 x 9.81 x 10
        ((0.0, 0.0, -10.0), 168.48),  # descent: a hover, nothing recovered
        ((20.0, 0.0, 0.0), 176.35),  # 20 m/s level flight
        ((0.0, -20.0, 0.0), 176.35),
        ((0.0, 0.0, 0.0), 168.48),  # hover
        ((6.0, 8.0, 0.0), 125.78),  # 10 m/s level flight, the cheapest speed here
    ],
)
def test_zeng2019_step_energy_level_flight_plus_climb(move, joules):
    e = step_energy(np.array(move), 1.0, EnergyConfig())
    assert float(e) == pytest.approx(joules, abs=0.01)


def test_a_climb_costs_more_than_hovering_and_a_descent_no_less():
    """World v1 fed the 3D speed to the level-flight formula: a 10 m climb cost 125.78 J,
    less than hovering, and the reward paid agents to bob up and down."""
    cfg = EnergyConfig()
    climb, down, hover = step_energy(np.array([[0, 0, 10.0], [0, 0, -10.0], [0, 0, 0]]), 1, cfg)
    assert climb > 10 * hover and down == hover


def test_paper_eq5_keeps_the_printed_formula_with_3d_speed():
    cfg = EnergyConfig(model="paper-eq5")
    e = step_energy(np.array([[6.0, 8.0, 0.0], [0.0, 0.0, 10.0], [0.0, 0.0, -10.0]]), 1.0, cfg)
    np.testing.assert_allclose(e, [313.25, 313.25, 313.25], atol=0.01)
    # dt = 2: the same displacement is 5 m/s, energy = 2 P(5)
    e2 = step_energy(np.array([6.0, 8.0, 0.0]), 2.0, cfg)
    assert e2 == pytest.approx(2 * float(propulsion_power(5.0, cfg)))


def test_climb_work_scales_with_mass_and_dt_leaves_it_alone():
    cfg = EnergyConfig(mass_kg=8.0)
    assert float(step_energy(np.array([0, 0, 10.0]), 1.0, cfg)) == pytest.approx(
        168.48 + 8 * 9.81 * 10, abs=0.01
    )
    # over dt = 2 s the climb's work is the same, the hover power counts twice
    assert float(step_energy(np.array([0, 0, 10.0]), 2.0, cfg)) == pytest.approx(
        2 * 168.48 + 8 * 9.81 * 10, abs=0.01
    )


def test_world_energy_per_step_and_reset_value():
    cfg = small_cfg(uavs=2, users=5)
    w = World(cfg, [3])
    info = w.reset()
    np.testing.assert_allclose(info.energy, 168.48, atol=0.01)
    assert info.executed.all()
    np.testing.assert_array_equal(info.energy_used, 0.0)
    moves = np.zeros((1, 2, 3))
    moves[0, 0] = (0.0, 0.0, 10.0)  # from the initial 100 m
    moves[0, 1] = (0.0, 0.0, -10.0)
    info = w.step(moves)
    assert info.executed.all()
    np.testing.assert_allclose(info.energy[0], [1738.08, 168.48], atol=0.01)
    np.testing.assert_allclose(info.energy_used, info.energy)
    np.testing.assert_allclose(info.energy_left, cfg.uavs.battery_j - info.energy)


def test_small_battery_dies_then_serves_and_interferes_with_no_one():
    cfg = small_cfg(uavs=2, users=2)
    # 20 m/s costs 176.35 W, hovering 168.48 W. Budget 3450 J: the mover dies at step 20
    # (20 x 176.35 = 3527 >= 3450 > 19 x 176.35), the hoverer at step 21.
    cfg.uavs.battery_mah = 3450.0 / (cfg.uavs.battery_voltage * 3.6)
    assert cfg.uavs.battery_j == pytest.approx(3450.0)
    w = World(cfg, [0])
    w.reset()
    uavs = np.array([[[300.0, 500.0, 100.0], [600.0, 500.0, 100.0]]])
    users = np.array([[[300.0, 500.0], [600.0, 520.0]]])
    info = w.set_positions(uavs, users)
    sinr_before = []
    for t in range(1, 22):
        mv = np.zeros((1, 2, 3))
        mv[0, 0, 0] = 20.0 if t % 2 else -20.0
        prev = info
        info = w.step(mv)
        if t < 20:
            assert info.alive.all() and not info.died.any()
            sinr_before.append(info.sinr[0, 1])
        if t == 20:
            np.testing.assert_array_equal(info.died[0], [True, False])
            np.testing.assert_array_equal(info.alive[0], [False, True])
            assert info.score[0, 0] == 0 and info.rate[0, 0] == 0
            assert info.score_free[0, 0] == 0
            # the other UAV's user no longer sees UAV 0's interference: SINR is now SNR
            assert info.sinr[0, 1] > 1000 * max(sinr_before)
            assert (info.serving[0] != 0).all()
            assert (info.neighbours[0] == -1).all()
            assert info.energy[0, 0] == pytest.approx(176.35, abs=0.01)
        if t == 21:
            assert info.energy[0, 0] == 0.0  # dead: no energy, no move
            np.testing.assert_array_equal(info.pos[0, 0], prev.pos[0, 0])
            assert not info.executed[0, 0]
            np.testing.assert_array_equal(info.died[0], [False, True])
            assert not info.alive.any()
            assert (info.serving[0] == -1).all()
    s = w.episode_summary()
    assert s["deaths"][0] == 2


def test_rejected_nan_or_huge_move_costs_a_hover():
    """A move the kinematics rejects (NaN, inf, longer than a step) is a hover: the UAV
    stays put and spends P(0), and the episode's energy stays finite."""
    cfg = small_cfg(uavs=3, users=5)
    w = World(cfg, [2])
    before = w.reset().pos
    moves = np.zeros((1, 3, 3))
    moves[0, 0] = (np.nan, 0.0, 0.0)
    moves[0, 1] = (np.inf, 0.0, 0.0)
    moves[0, 2] = (0.0, 500.0, 0.0)
    info = w.step(moves)
    assert not info.executed.any()
    np.testing.assert_array_equal(info.pos, before)
    np.testing.assert_allclose(info.energy, 168.48, atol=0.01)
    s = w.episode_summary()
    assert np.isfinite(s["total_energy_j"]).all()
    assert s["total_energy_j"][0] == pytest.approx(3 * 168.48, abs=0.03)


def test_step_discrete_equals_step_of_the_same_moves_bit_for_bit():
    """The swarm's discrete path looks each action's energy up; the general path computes it
    (memoised per displacement, or vectorised for big batches): the same floats."""
    from skycell.hub import energy

    cfg = small_cfg(uavs=6, users=30, mobility="gmm")
    cfg.uavs.battery_mah = 150.0  # 12 kJ: some die on the way, and dead UAVs spend nothing
    rng = np.random.default_rng(3)
    for seeds in ([4], [4, 5, 6]):
        a, b = World(cfg, seeds), World(cfg, seeds)
        a.reset(), b.reset()
        for _ in range(60):
            index = rng.integers(0, 7, (len(seeds), 6))
            x = a.step_discrete(index)
            y = b.step(World.discrete_moves(index, cfg))
            for f in ("energy", "energy_used", "pos", "executed", "alive", "sinr"):
                np.testing.assert_array_equal(getattr(x, f), getattr(y, f), err_msg=f)
        assert x.died.any() or not x.alive.all()
    # and the vectorised path of big batches gives the memo's floats
    se = energy.StepEnergy(1.0, cfg.energy)
    table = World.action_table(cfg)
    index = rng.integers(0, 7, (20, 6))
    executed = rng.random((20, 6)) < 0.8
    big = se(table[index], executed)[0]  # 120 > SMALL: vectorised
    np.testing.assert_array_equal(big, se.discrete(index, executed, table)[0])
    small = np.concatenate([se(table[index[r : r + 1]], executed[r : r + 1])[0] for r in range(20)])
    np.testing.assert_array_equal(big, small)
