"""MADDPG's coverage range (docs/MODEL.md, MADDPG): the hub's free range (world.channel.
free_range_m) makes the interference-free figures depend on where the UAVs fly, its absence
leaves every number as it was, a batch still equals its single runs, and Liu's reward on it
tells a spread swarm from a bunched one where the interference-free reward cannot."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from _world_helpers import mixed_cfg
from _world_helpers import trajectory as world_trajectory

from skycell.agent.methods import MaddpgPolicy
from skycell.hub import channel
from skycell.hub.config import ChannelConfig
from skycell.hub.coordinator import Coordinator
from skycell.hub.world import StepInfo, World
from skycell.protocol import keys
from skycell.protocol.codec import encode
from skycell.protocol.config import ConfigError, from_mapping, to_mapping
from skycell.protocol.messages import Action
from skycell.tools import scenario as sc

FIELDS = [f.name for f in dataclasses.fields(StepInfo)]
# eight UAVs at 100 m: one over the middle of each 250 m x 500 m eighth of the area, or all
# on a 30 m ring around its centre (23 m apart, beyond d_col)
SPREAD = [(125.0 + 250.0 * (j % 4), 250.0 + 500.0 * (j // 4), 100.0) for j in range(8)]
BUNCHED = [
    (500.0 + 30.0 * math.cos(j * math.pi / 4), 500.0 + 30.0 * math.sin(j * math.pi / 4), 100.0)
    for j in range(8)
]
HOVER = 6


def placed(overrides: list[str], uavs) -> StepInfo:
    """The paper's world (8 UAVs, 400 users) of `overrides`, its UAVs put at `uavs`."""
    s = sc.load("paper-gmm", ["steps=5", *overrides])
    w = World(s.world, seeds=[4])
    w.reset()
    return w.set_positions(np.array([uavs], float))


def by_the_book(user_xy, pos, cfg: ChannelConfig) -> np.ndarray:
    """(U,) interference-free scores written out in float64 from the formulas: a user counts
    for its strongest UAV when that link's SNR beats the threshold (disk: for the strongest
    UAV whose disk covers it) and, with a range, that UAV is within it (3D)."""
    p, noise = 10 ** ((cfg.tx_power_dbm - 30) / 10), 10 ** ((cfg.noise_dbm - 30) / 10)
    c = 299_792_458.0
    out = np.zeros(len(pos), int)
    for u in user_xy:
        pw, d = [], []
        for x, y, h in pos:
            r = math.hypot(x - u[0], y - u[1])
            d.append(math.hypot(r, h))
            fspl = 20 * math.log10(4 * math.pi * cfg.carrier_hz * d[-1] / c)
            if cfg.model == "a2g":
                a, b, eta_los, eta_nlos = cfg.a2g
                pl = 1 / (1 + a * math.exp(-b * (math.degrees(math.atan2(h, r)) - a)))
                fspl += pl * eta_los + (1 - pl) * eta_nlos
            pw.append(p * 10 ** (-fspl / 10))
        if cfg.model == "disk":
            k2 = cfg.disk_factor**2 - 1
            pw = [w if math.hypot(x - u[0], y - u[1]) ** 2 <= h * h * k2 else -1.0
                  for w, (x, y, h) in zip(pw, pos, strict=True)]  # fmt: skip
        best = int(np.argmax(pw))  # ties to the lower id
        near = cfg.free_range_m == 0 or d[best] <= cfg.free_range_m
        if pw[best] / noise > 10 ** (cfg.sinr_threshold_db / 10) and near:
            out[best] += 1
    return out


def test_a_free_range_counts_only_users_near_their_strongest_uav():
    """Against the count by hand: the range removes exactly the users whose strongest UAV is
    beyond it, for every channel model."""
    rng = np.random.default_rng(5)
    user_xy = rng.uniform(0, 1000, (60, 2))
    pos = [(200.0, 300.0, 100.0), (700.0, 650.0, 180.0), (450.0, 500.0, 60.0)]
    for model in ("a2g", "los", "disk"):
        for rng_m in (0.0, 150.0, 260.0):
            cfg = ChannelConfig(model=model, free_range_m=rng_m)
            res = channel.compute_channel(
                user_xy[None], np.array([pos]), np.ones((1, 3), bool),
                channel.ChannelConstants.from_config(cfg),
            )  # fmt: skip
            ref = by_the_book(user_xy, pos, cfg)
            np.testing.assert_array_equal(res.score_free[0], ref, err_msg=f"{model} {rng_m}")
            if rng_m == 150.0:  # the range binds for some users, not all
                assert 0 < ref.sum() < by_the_book(user_xy, pos, ChannelConfig(model=model)).sum()


def test_the_range_makes_interference_free_coverage_depend_on_the_placement():
    """Under a2g every user is interference-free covered from anywhere: without a range a
    bunched swarm scores all 400 as a spread one does. With MADDPG's 250 m the bunched swarm
    loses most of them, and fairness_free with them."""
    blind = [
        placed(["method=maddpg", "maddpg.reward=interference-free"], p) for p in (SPREAD, BUNCHED)
    ]
    assert [int(i.score_free.sum()) for i in blind] == [400, 400]
    assert blind[0].fairness_free[0] == blind[1].fairness_free[0] == 1.0
    spread, bunched = (placed(["method=maddpg"], p) for p in (SPREAD, BUNCHED))
    assert spread.score_free.sum() > 2 * bunched.score_free.sum() > 0
    assert spread.fairness_free[0] > bunched.fairness_free[0]
    # only the interference-free figures move: the real channel is the same world
    for f in ("serving", "sinr", "score", "rate", "coverage"):
        np.testing.assert_array_equal(getattr(spread, f), getattr(blind[0], f), err_msg=f)


def trajectory(cfg, seeds, rows=None, steps=12, episodes=2):
    return world_trajectory(cfg, seeds, rows, steps, episodes)


def _equal(a, b, r=None):
    for x, y in zip(a, b, strict=True):
        assert x.step == y.step
        for f in FIELDS:
            p, q = getattr(x, f), getattr(y, f)
            if isinstance(p, np.ndarray):
                np.testing.assert_array_equal(p if r is None else p[r], q if r is None else q[0], f)


def test_range_zero_is_the_world_without_the_field():
    """A channel mapping without free_range_m (every scenario and checkpoint before it) and
    one with 0 give the same run bit for bit and the same fingerprint, so what was trained
    before still fits; a range does change the run's free figures."""
    old = to_mapping(ChannelConfig())
    del old["free_range_m"]
    cfg_old, cfg_zero, cfg_range = mixed_cfg(), mixed_cfg(), mixed_cfg()
    cfg_old.channel = from_mapping(ChannelConfig, old)
    cfg_range.channel.free_range_m = 150.0
    assert cfg_old.model_fingerprint() == cfg_zero.model_fingerprint()
    assert "free_range_m" not in cfg_zero.model_fingerprint()["channel"]
    assert cfg_range.model_fingerprint()["channel"]["free_range_m"] == 150.0
    a, asum = trajectory(cfg_old, [3, 1])
    b, bsum = trajectory(cfg_zero, [3, 1])
    _equal(a, b)
    assert asum.keys() == bsum.keys() and all(np.array_equal(asum[k], bsum[k]) for k in asum)
    c, _ = trajectory(cfg_range, [3, 1])
    assert sum(int(i.score_free.sum()) for i in c) < sum(int(i.score_free.sum()) for i in a)


def test_with_a_range_a_batch_equals_its_single_runs():
    cfg = mixed_cfg()
    cfg.channel.free_range_m = 150.0
    seeds = [3, 1, 4]
    batch, bsum = trajectory(cfg, seeds)
    assert 0 < sum(int(i.score_free.sum()) for i in batch)
    for r, s in enumerate(seeds):
        single, ssum = trajectory(cfg, [s], rows=[r])
        _equal(batch, single, r)
        for k in bsum:
            assert bsum[k][r] == ssum[k][0], k


@pytest.mark.parametrize("model", ["a2g", "los", "disk"])
def test_with_a_range_fast_tiled_and_threaded_channels_agree(monkeypatch, model):
    """Paper size, dead UAVs: the one-tile shortcut, the tiled path, tiles on threads and
    single runs give the same free flags and scores bit for bit."""
    rng = np.random.default_rng(11)
    k = channel.ChannelConstants.from_config(ChannelConfig(model=model, free_range_m=200.0))
    R, U, N = 9, 8, 400
    user_xy = rng.uniform(0, 1000, (R, N, 2))
    pos = np.concatenate([rng.uniform(0, 1000, (R, U, 2)), rng.uniform(50, 300, (R, U, 1))], 2)
    alive = rng.random((R, U)) < 0.8
    singles = [channel.compute_channel(user_xy[r : r + 1], pos[r : r + 1], alive[r : r + 1], k)
               for r in range(R)]  # fmt: skip
    k0 = channel.ChannelConstants.from_config(ChannelConfig(model=model))
    unbound = channel.compute_channel(user_xy, pos, alive, k0)
    assert 0 < sum(int(s.score_free.sum()) for s in singles) < unbound.score_free.sum()
    monkeypatch.setattr(channel, "TILE_ELEMENTS", 1 << 14)  # several user tiles, on threads
    tiled = channel.compute_channel(user_xy, pos, alive, k)
    monkeypatch.setattr(channel, "FAST_PATH", False)
    slow_single = channel.compute_channel(user_xy[:1], pos[:1], alive[:1], k)
    for f in ("serving", "nearest", "free_connected", "score", "score_free"):
        np.testing.assert_array_equal(getattr(slow_single, f), getattr(singles[0], f), f)
        for r in range(R):
            np.testing.assert_array_equal(getattr(tiled, f)[r], getattr(singles[r], f)[0], f)


def _reward_of(placement, overrides: list[str]) -> float:
    """The swarm's mean MADDPG reward of one hovering step at `placement`, through the
    policies and the hub's observations and telemetry as a live swarm would run them."""
    s = sc.load("paper-gmm", ["method=maddpg", "steps=5", "episodes=1", *overrides])
    hub = Coordinator(World(s.world, seeds=[4]), 1, lambda k, p: None, topology="global")
    hub.start_episode()
    hub.info = hub.world.set_positions(np.array([placement], float))
    policies = [MaddpgPolicy(j, 8, 0, s.agent) for j in range(8)]
    for step in range(2):
        obs = hub.observations()
        tel = {j: p.telemetry(obs[j]) for j, p in enumerate(policies)}
        for j, p in enumerate(policies):
            p.prepare(obs[j], {k: tel[k] for k in obs[j].neighbours})
            p.act_prepared(obs[j])  # its move is not flown: the swarm hovers where placed
            if step == 0:
                hover = Action(agent=j, episode=hub.episode, step=step, index=HOVER)
                hub.on_action(keys.action(j, hub.prefix), encode(hover))
        if step == 0:
            assert hub.ready
            hub.advance()
    return float(np.mean([p.last_reward.total for p in policies]))


def test_maddpg_reward_ranks_a_spread_swarm_above_a_bunched_one_only_with_the_range():
    cov = [_reward_of(p, []) for p in (SPREAD, BUNCHED)]
    blind = [_reward_of(p, ["maddpg.reward=interference-free"]) for p in (SPREAD, BUNCHED)]
    assert cov[0] > 2 * cov[1] > 0, cov
    assert blind[0] == blind[1] > 0, blind  # a2g: every user counts from anywhere


# ------------------------------------------------------------------ configuration


def test_the_loader_sets_the_hub_range_from_the_maddpg_reward():
    s = sc.load("paper-gmm", ["method=maddpg"])
    assert s.agent.maddpg.reward == "coverage-range" and s.agent.maddpg.coverage_range_m == 250
    assert s.world.channel.free_range_m == 250.0
    wide = sc.load("paper-gmm", ["method=maddpg", "maddpg.coverage_range_m=400"])
    assert wide.world.channel.free_range_m == 400.0
    assert sc.load(data=wide.to_dict()) == wide  # derived again, not carried
    blind = sc.load("paper-gmm", ["method=maddpg", "maddpg.reward=interference-free"])
    assert blind.world.channel.free_range_m == 0.0
    for method in ("cmad", "mad", "random", "hover"):  # no other method reads the free figures
        assert sc.load("paper-gmm", [f"method={method}"]).world.channel.free_range_m == 0.0


@pytest.mark.parametrize(
    ("overrides", "field", "needles"),
    [
        (["maddpg.reward=coverage"], "agent.maddpg.reward",
         ["'coverage-range', 'interference-free'"]),
        (["maddpg.reward=interference-free", "maddpg.coverage_range_m=300"],
         "agent.maddpg.coverage_range_m", ["a reward option on a method that does not use it"]),
        (["maddpg.coverage_range_m=0"], "agent.maddpg.coverage_range_m", ["> 0"]),
        (["maddpg.coverage_range_m=nan"], "agent.maddpg.coverage_range_m", ["finite"]),
        (["channel.free_range_m=250"], "world.channel.free_range_m",
         ["agent.maddpg.reward", "agent.maddpg.coverage_range_m", "instead"]),
    ],
)  # fmt: skip
def test_bad_maddpg_reward_settings_are_one_line_errors(overrides, field, needles):
    with pytest.raises(ConfigError) as e:
        sc.load("paper-gmm", ["method=maddpg", *overrides])
    msg = str(e.value)
    assert e.value.field == field and "\n" not in msg, msg
    for n in needles:
        assert n in msg, msg


def test_a_bad_free_range_on_the_world_names_the_field():
    for value in (-1.0, math.inf, math.nan):
        cfg = mixed_cfg()
        cfg.channel.free_range_m = value
        with pytest.raises(ConfigError, match="free_range_m.*finite and >= 0"):
            World(cfg, [0])


def test_a_mapping_from_before_the_reward_choice_keeps_its_reward():
    """A checkpoint's scenario written before agent.maddpg.reward existed was trained on the
    interference-free reward: it loads as that, in the world it was trained in."""
    d = sc.load("paper-gmm", ["method=maddpg"]).to_dict()
    del d["agent"]["maddpg"]["reward"], d["agent"]["maddpg"]["coverage_range_m"]
    s = sc.load(data=d)
    assert s.agent.maddpg.reward == "interference-free" and s.world.channel.free_range_m == 0
    # a hand-written partial mapping is not mistaken for one: it gets today's default
    part = sc.load(data={"method": "maddpg", "agent": {"maddpg": {"tau": 0.02}}})
    assert part.agent.maddpg.reward == "coverage-range"
