"""Path loss, SINR, association and rates (docs/MODEL.md, Channel) against an independent float64
computation by the book, for every channel model, and Al-Hourani's reference values."""

from __future__ import annotations

import math

import numpy as np
import pytest
from _world_helpers import small_cfg

from skycell.hub import channel as ch
from skycell.hub.channel import db_to_linear, dbm_to_watt, p_los, path_loss_db
from skycell.hub.config import A2G_ENVIRONMENTS, ChannelConfig, WorldConfig
from skycell.hub.world import World
from skycell.protocol.config import ConfigError

C = 299_792_458.0


def received_powers(cfg: ChannelConfig, uavs, user) -> tuple[list[float], float]:
    """Received powers in watts from each UAV at one user, and the noise power, written out
    from the formulas (not through the project's code)."""
    p = 10 ** ((cfg.tx_power_dbm - 30) / 10)
    noise = 10 ** ((cfg.noise_dbm - 30) / 10)
    out = []
    for x, y, h in uavs:
        r = math.hypot(x - user[0], y - user[1])
        d = math.hypot(r, h)
        if cfg.model == "a2g":
            a, b, eta_los, eta_nlos = A2G_ENVIRONMENTS[cfg.environment]
            theta = math.degrees(math.atan2(h, r))
            pl = 1 / (1 + a * math.exp(-b * (theta - a)))
            fspl = 20 * math.log10(4 * math.pi * cfg.carrier_hz * d / C)
            loss_db = fspl + pl * eta_los + (1 - pl) * eta_nlos
            out.append(p * 10 ** (-loss_db / 10))
        else:
            beta = (C / (4 * math.pi * cfg.carrier_hz)) ** 2
            out.append(beta * p * d**-cfg.path_loss_exponent)
    return out, noise


def reference(cfg: ChannelConfig, uavs, users):
    """(serving, sinr, per-UAV scores, per-UAV rates, interference-free scores) by the book."""
    thr = 10 ** (cfg.sinr_threshold_db / 10)
    serving, sinrs = [], []
    score, rate, free = np.zeros(len(uavs), int), np.zeros(len(uavs)), np.zeros(len(uavs), int)
    for u in users:
        pw, noise = received_powers(cfg, uavs, u)
        best = int(np.argmax(pw))  # strongest; ties to the lower id
        if cfg.model == "disk":
            radius = [h * math.sqrt(cfg.disk_factor**2 - 1) for _, _, h in uavs]
            cover = [
                math.hypot(x - u[0], y - u[1]) <= rad
                for (x, y, _), rad in zip(uavs, radius, strict=True)
            ]
            cands = [j for j in range(len(uavs)) if cover[j]]
            j = max(cands, key=lambda i: (pw[i], -i)) if cands else -1
            interf = sum(pw) - pw[j] if cfg.interference else 0.0
            sinr = pw[j] / (interf + noise) if j >= 0 else 0.0
            conn = j >= 0
            if conn:
                free[j] += 1
        else:
            j = best
            interf = sum(pw) - pw[j] if cfg.interference else 0.0
            sinr = pw[j] / (interf + noise)
            conn = sinr > thr
            if pw[best] / noise > thr:
                free[best] += 1
        serving.append(j if conn else -1)
        sinrs.append(sinr)
        if conn:
            score[j] += 1
            rate[j] += cfg.bandwidth_hz * math.log2(1 + sinr)
    return serving, sinrs, score, rate, free


def world_at(cfg: WorldConfig, uavs, users):
    w = World(cfg, [0])
    w.reset()
    return w.set_positions(np.array([uavs], float), np.array([users], float))


LAYOUTS = [
    # two UAVs: one user below each, one half way, one off to the side
    (
        [(100.0, 100.0, 100.0), (400.0, 100.0, 100.0)],
        [(100.0, 100.0), (250.0, 100.0), (390.0, 120.0), (600.0, 300.0)],
    ),
    # three UAVs at three altitudes
    (
        [(500.0, 500.0, 100.0), (700.0, 500.0, 150.0), (500.0, 800.0, 50.0)],
        [(520.0, 510.0), (650.0, 700.0), (560.0, 500.0), (500.0, 760.0), (900.0, 100.0)],
    ),
]
MODELS = [
    ("a2g", "urban", True),
    ("a2g", "suburban", True),
    ("a2g", "dense-urban", True),
    ("a2g", "highrise-urban", True),
    ("a2g", "urban", False),
    ("los", "urban", True),
    ("los", "urban", False),
    ("disk", "urban", True),
    ("disk", "urban", False),
]


@pytest.mark.parametrize(("model", "env", "interference"), MODELS)
@pytest.mark.parametrize("layout", range(len(LAYOUTS)))
def test_channel_equals_the_book(model, env, interference, layout):
    uavs, users = LAYOUTS[layout]
    cfg = small_cfg(uavs=len(uavs), users=len(users))
    cfg.channel.model, cfg.channel.environment = model, env
    cfg.channel.interference = interference
    info = world_at(cfg, uavs, users)
    serving, sinr, score, rate, free = reference(cfg.channel, uavs, users)
    np.testing.assert_array_equal(info.serving[0], serving)
    # the interference is float32 g_sum - g_max: its relative error grows like eps * SINR,
    # ~3e-4 at this layout's largest SINR (4268), i.e. ~6e-5 of the SINR itself
    np.testing.assert_allclose(info.sinr[0], sinr, rtol=1e-4)
    np.testing.assert_array_equal(info.score[0], score)
    np.testing.assert_allclose(info.rate[0], rate, rtol=2e-5)
    np.testing.assert_array_equal(info.score_free[0], free)
    assert info.coverage[0] == pytest.approx(np.mean(np.array(serving) >= 0))


def test_the_layouts_tell_the_models_apart():
    """The hand layouts are not degenerate: the models disagree on who is connected."""
    uavs, users = LAYOUTS[1]
    outcomes = set()
    for model, env, interference in MODELS:
        c = ChannelConfig(model=model, environment=env, interference=interference)
        outcomes.add(tuple(reference(c, uavs, users)[0]))
    assert len(outcomes) >= 4


def test_db_conversions():
    assert dbm_to_watt(20.0) == pytest.approx(0.1)
    assert dbm_to_watt(-130.0) == pytest.approx(1e-16)
    assert db_to_linear(5.0) == pytest.approx(3.16227766)
    assert db_to_linear(0.0) == 1.0


def test_beta_is_free_space_gain():
    assert ChannelConfig().beta == pytest.approx(1.4239e-4, rel=1e-3)


@pytest.mark.parametrize("env", list(A2G_ENVIRONMENTS))
def test_p_los_closed_form(env):
    a, b, _, _ = A2G_ENVIRONMENTS[env]
    for theta in (10.0, 30.0, 45.0, 60.0, 89.0):
        assert p_los(theta, a, b) == pytest.approx(1 / (1 + a * math.exp(-b * (theta - a))))
    # at theta = a the exponent vanishes: p = 1 / (1 + a)
    assert p_los(a, a, b) == pytest.approx(1 / (1 + a))
    # more elevation, more LoS
    assert np.all(np.diff(p_los(np.linspace(1, 89, 50), a, b)) > 0)


def test_p_los_takes_degrees_in_the_channel():
    """The channel's excess loss at elevation theta is eta_NLoS + p_los (eta_LoS - eta_NLoS)
    with p_los of theta in degrees (radians would put every link near p_los(0))."""
    cfg = ChannelConfig(model="a2g", environment="urban")
    a, b, eta_los, eta_nlos = cfg.a2g
    for theta in (15.0, 42.0, 70.0):
        h = 100.0
        r = h / math.tan(math.radians(theta))
        d = math.hypot(h, r)
        fspl = 20 * math.log10(4 * math.pi * cfg.carrier_hz * d / C)
        p = 1 / (1 + a * math.exp(-b * (theta - a)))
        expected = fspl + p * eta_los + (1 - p) * eta_nlos
        assert float(path_loss_db(h, r, cfg)) == pytest.approx(expected, abs=2e-4)


def _max_radius(h: np.ndarray, cfg: ChannelConfig, pl_max: float) -> np.ndarray:
    """Largest horizontal distance at altitude h with path loss <= pl_max (bisection; the
    loss grows with distance at a fixed altitude)."""
    lo, hi = np.zeros_like(h), np.full_like(h, 50_000.0)
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        ok = path_loss_db(h, mid, cfg) <= pl_max
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    return lo


@pytest.mark.parametrize(
    ("env", "angle"),
    [("suburban", 20.34), ("urban", 42.44), ("dense-urban", 54.62), ("highrise-urban", 75.52)],
)
@pytest.mark.parametrize("pl_max", [100.0, 110.0])
def test_al_hourani_optimal_elevation(env, angle, pl_max):
    """The altitude that maximises the coverage radius for a maximum path loss sits at
    Al-Hourani's optimal elevation angle (their Table I / Fig. 3, 2 GHz)."""
    cfg = ChannelConfig(model="a2g", environment=env)
    h = np.linspace(1.0, 6000.0, 12000)
    r = _max_radius(h, cfg, pl_max)
    i = int(np.argmax(r))
    assert 0 < i < h.size - 1  # an interior optimum, not the grid's edge
    assert math.degrees(math.atan2(h[i], r[i])) == pytest.approx(angle, abs=1.5)


def _hover_coverage(model: str, altitude: float, users: np.ndarray) -> float:
    cfg = ChannelConfig(model=model)
    k = ch.ChannelConstants.from_config(cfg)
    grid = [(x, y) for x in (125.0, 375.0, 625.0, 875.0) for y in (250.0, 750.0)]
    pos = np.array([[(x, y, altitude) for x, y in grid]])
    res = ch.compute_channel(users, pos, np.ones((1, 8), bool), k)
    return float((res.serving >= 0).mean())


def test_a2g_has_an_interior_best_altitude_and_los_descends():
    users = np.random.default_rng(0).uniform(0, 1000, (1, 2000, 2))
    heights = np.arange(50.0, 301.0, 25.0)
    a2g = [_hover_coverage("a2g", h, users) for h in heights]
    los = [_hover_coverage("los", h, users) for h in heights]
    best = int(np.argmax(a2g))
    assert 0 < best < len(heights) - 1, a2g
    assert a2g[best] > a2g[0] + 0.05 and a2g[best] > a2g[-1] + 0.05
    assert int(np.argmax(los)) == 0, los
    assert max(a2g) > 2 * max(los)


def test_sample_los_draws_per_link_and_averages_to_the_mean_model():
    """sample_los: every link is either LoS or NLoS (its loss is FSPL + eta_LoS or + eta_NLoS),
    drawn from p_los; over many links the LoS fraction matches p_los."""
    cfg = ChannelConfig(model="a2g", environment="urban", sample_los=True)
    a, b, eta_los, eta_nlos = cfg.a2g
    h, r = 100.0, 100.0  # theta = 45 degrees
    u = np.random.default_rng(1).random(20000)
    pl = path_loss_db(np.full(u.shape, h), np.full(u.shape, r), cfg, los_u=u)
    fspl = 20 * math.log10(4 * math.pi * cfg.carrier_hz * math.hypot(h, r) / C)
    is_los = np.isclose(pl, fspl + eta_los, atol=1e-3)
    is_nlos = np.isclose(pl, fspl + eta_nlos, atol=1e-3)
    assert np.all(is_los | is_nlos)
    assert is_los.mean() == pytest.approx(float(p_los(45.0, a, b)), abs=0.01)


def test_sample_los_world_is_seeded_and_batch_equals_single_runs():
    cfg = small_cfg(uavs=4, users=60, mobility="gmm")
    cfg.channel.sample_los = True
    seeds = [5, 9, 2]
    batch = World(cfg, seeds)
    singles = [World(cfg, [s]) for s in seeds]
    batch.reset()
    for w in singles:
        w.reset()
    rng = np.random.default_rng(0)
    for _ in range(6):
        mv = World.discrete_moves(rng.integers(0, 7, (3, 4)), cfg)
        b = batch.step(mv)
        for r, w in enumerate(singles):
            s = w.step(mv[r : r + 1])
            np.testing.assert_array_equal(b.serving[r], s.serving[0])
            np.testing.assert_array_equal(b.sinr[r], s.sinr[0])
    again = World(cfg, seeds)
    again.reset()
    rng = np.random.default_rng(0)
    for _ in range(6):
        last = again.step(World.discrete_moves(rng.integers(0, 7, (3, 4)), cfg))
    np.testing.assert_array_equal(last.sinr, b.sinr)
    # the draws matter: the mean-loss world differs
    cfg.channel.sample_los = False
    mean_world = World(cfg, seeds)
    mean_world.reset()
    rng = np.random.default_rng(0)
    for _ in range(6):
        m = mean_world.step(World.discrete_moves(rng.integers(0, 7, (3, 4)), cfg))
    assert not np.array_equal(m.sinr, b.sinr)


def test_sample_los_without_the_runs_rng_is_refused():
    k = ch.ChannelConstants.from_config(ChannelConfig(sample_los=True))
    with pytest.raises(ValueError, match="sample_los"):
        ch.compute_channel(np.zeros((1, 3, 2)), np.full((1, 2, 3), 100.0), np.ones((1, 2), bool), k)


def test_noise_matters_far_away():
    """One UAV, a user far enough that SNR falls below 5 dB: not connected, even alone."""
    cfg = small_cfg(uavs=1, users=2)
    cfg.channel.model = "los"
    cfg.area.width = cfg.area.height = 1e6
    pw, noise = received_powers(cfg.channel, [(0.0, 0.0, 100.0)], (300_000.0, 0.0))
    assert pw[0] / noise < db_to_linear(5)
    info = world_at(cfg, [(0.0, 0.0, 100.0)], [(300_000.0, 0.0), (100_000.0, 0.0)])
    pw2, _ = received_powers(cfg.channel, [(0.0, 0.0, 100.0)], (100_000.0, 0.0))
    assert pw2[0] / noise > db_to_linear(5)
    np.testing.assert_array_equal(info.serving[0], [-1, 0])


@pytest.mark.parametrize(
    ("field", "value", "needle"),
    [
        ("model", "fancy", "'a2g', 'los', 'disk'"),
        ("model", "sinr", "now 'los'"),
        ("environment", "lunar", "'urban'"),
        ("carrier_hz", 0.0, "> 0"),
        ("carrier_hz", -2e9, "> 0"),
    ],
)
def test_bad_channel_config_names_the_field(field, value, needle):
    cfg = WorldConfig()
    setattr(cfg.channel, field, value)
    with pytest.raises(ConfigError) as e:
        World(cfg, [0])
    assert field in str(e.value) and needle in str(e.value)


def test_sample_los_needs_a2g():
    cfg = WorldConfig()
    cfg.channel.model, cfg.channel.sample_los = "los", True
    with pytest.raises(ConfigError, match="sample_los.*a2g"):
        World(cfg, [0])
