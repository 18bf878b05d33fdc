"""The `spread` reference policy (docs/MODEL.md, Reference policies): its placement, its
configuration and refusals, that its UAVs arrive and then hover, that the evaluator's batch is
the swarm's run, that it beats hover and random on energy efficiency, and the command line."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skycell.agent.reference import (
    ARRIVED_M,
    HOVER_INDEX,
    SpreadPolicy,
    spread_grid,
    spread_placement,
    spread_targets,
)
from skycell.hub.world import World
from skycell.protocol.config import ConfigError
from skycell.protocol.messages import Observation
from skycell.tools import scenario as sc
from skycell.tools.learn.evaluate import BatchedSpread, evaluate
from skycell.tools.swarm.local_swarm import run_local

SKYCELL = str(Path(sys.executable).with_name("skycell"))
ROOT = Path(__file__).resolve().parents[1]
FEW_USERS = ["users.0.count=60", "users.1.count=60"]


def spread(*overrides: str) -> sc.Scenario:
    return sc.load("paper-gmm", ["method=spread", *overrides])


# ------------------------------------------------------------------ placement


def test_8_uavs_on_a_square_area_take_a_4_by_2_grid_and_the_area_s_shape_decides():
    assert spread_grid(8, 1000.0, 1000.0) == (4, 2)  # no place wasted; 3 x 3 would waste one
    assert spread_grid(8, 2000.0, 1000.0) == (2, 4)  # square cells on a 2:1 area
    assert spread_grid(9, 1000.0, 1000.0) == (3, 3)
    assert spread_grid(12, 1000.0, 1000.0) == (4, 3)
    assert spread_grid(8, 1000.0, 1000.0, (3, 3)) == (3, 3)  # a grid given is taken
    # row-major: UAV 1 beside UAV 0 in the first row, UAV 2 starts the second
    p = spread_placement(8, 1000.0, 1000.0, 120.0)
    assert p[:3].tolist() == [[250.0, 125.0, 120.0], [750.0, 125.0, 120.0], [250.0, 375.0, 120.0]]


@pytest.mark.parametrize("count", [2, 5, 8, 12])
def test_the_targets_are_distinct_d_col_apart_inside_the_area_at_the_altitude(count):
    s = spread(f"uavs.count={count}")
    t = spread_targets(count, s.agent)
    a = s.world.area
    assert t.shape == (count, 3)
    gaps = [np.linalg.norm(t[i] - t[k]) for i, k in itertools.combinations(range(count), 2)]
    assert min(gaps) >= s.world.uavs.d_col
    assert (t[:, 0] > 0).all() and (t[:, 0] < a.width).all()
    assert (t[:, 1] > 0).all() and (t[:, 1] < a.height).all()
    assert (t[:, 2] == s.world.uavs.initial_altitude).all()


# ------------------------------------------------------------------ configuration


def test_the_altitude_defaults_to_the_start_altitude_and_can_be_set():
    assert spread().agent.spread.flight_altitude == 100.0
    assert spread("uavs.initial_altitude=150").agent.spread.flight_altitude == 150.0
    s = spread("spread.altitude=120", "spread.grid=[2, 4]")
    assert s.agent.spread.flight_altitude == 120.0 and s.agent.spread.grid == (2, 4)
    assert (spread_targets(8, s.agent)[:, 2] == 120.0).all()
    # to_dict keeps what was set, not what it was derived into
    again = sc.load(data=s.to_dict(), overrides=["uavs.initial_altitude=150"])
    assert again.agent.spread.flight_altitude == 120.0
    unset = sc.load(data=spread().to_dict(), overrides=["uavs.initial_altitude=150"])
    assert unset.agent.spread.flight_altitude == 150.0


def test_a_scenario_file_sets_the_spread_section(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text('method = "spread"\n[agent.spread]\naltitude = 80.0\ngrid = [3, 3]\n')
    s = sc.load(str(f))
    assert (s.agent.spread.flight_altitude, s.agent.spread.grid) == (80.0, (3, 3))


@pytest.mark.parametrize(
    ("override", "field", "says"),
    [
        ("spread.grid=[2, 3]", "agent.spread.grid", "more UAVs than places"),
        ("spread.grid=[3]", "agent.spread.grid", "[rows, cols]"),
        ("spread.grid=[0, 9]", "agent.spread.grid", ">= 1"),
        ("spread.altitude=400", "agent.spread.altitude", "altitude band [50, 300]"),
        ("spread.altitude=20", "agent.spread.altitude", "altitude band [50, 300]"),
        ("spread.altitude=-5", "agent.spread.altitude", "must be > 0"),
        ("spread.altitude=0", "agent.spread.altitude", "must be > 0"),
        ("spread.flight_altitude=120", "agent.spread.flight_altitude", "agent.spread.altitude"),
    ],
)
def test_bad_spread_settings_are_one_line_errors_naming_the_field(override, field, says):
    with pytest.raises(ConfigError) as e:
        spread(override)
    assert e.value.field == field and says in str(e.value)
    assert "\n" not in str(e.value)


def test_cells_closer_than_d_col_are_refused_only_where_the_placement_is_flown():
    small = ["area.width=60", "area.height=60"]  # 4 x 2 cells of 30 x 15 m: 15 m apart
    with pytest.raises(ConfigError) as e:
        spread(*small)
    assert e.value.field == "agent.spread.grid" and "d_col = 20" in str(e.value)
    assert sc.load("paper-gmm", ["method=cmad", *small]).method == "cmad"


def test_the_placement_function_refuses_a_grid_too_small():
    with pytest.raises(ConfigError) as e:
        spread_grid(8, 1000.0, 1000.0, (2, 3))
    assert e.value.field == "agent.spread.grid" and "more UAVs than places" in str(e.value)


# ------------------------------------------------------------------ the moves


def _obs(pos, executed=True, alive=True, step=1) -> Observation:
    return Observation(
        episode=0, step=step, agent=0, pos=pos, score=0, energy=168.48, energy_used=0.0,
        energy_left=1e6, alive=alive, executed=executed, neighbours=(), audience=(),
        neighbourhood_score=0, score_free=0, fairness_free=0.0, n_users=400, done=False,
    )  # fmt: skip


def test_one_agent_steps_at_most_the_world_s_steps_lands_on_its_target_and_sidesteps():
    s = spread("spread.altitude=130")
    pol = SpreadPolicy(0, 8, 0, s.agent)
    target = (250.0, 125.0, 130.0)
    assert tuple(pol.target) == target
    far = np.array(pol.act(_obs((900.0, 800.0, 100.0)), {}).move)
    assert far[2] == pytest.approx(s.world.uavs.z_step, abs=1e-4)  # a full climb
    # and as far across as the world's largest step leaves room for: sqrt(20^2 - 10^2)
    assert np.hypot(far[0], far[1]) == pytest.approx(np.sqrt(300.0), abs=1e-3)
    assert np.linalg.norm(far) <= max(s.world.uavs.xy_step, s.world.uavs.z_step)  # not refused
    assert np.dot(far[:2], np.array(target[:2]) - (900.0, 800.0)) > 0  # towards the target
    near = pol.act(_obs((245.0, 127.0, 128.0)), {}).move
    assert near == pytest.approx((5.0, -2.0, 2.0), abs=1e-5)  # the last step lands on it
    assert pol.act(_obs((250.0, 125.0, 130.0)), {}).move == (0.0, 0.0, 0.0)
    # refused: a level step to the left of the direct heading, then to the right
    pol = SpreadPolicy(0, 8, 0, s.agent)
    left = np.array(pol.act(_obs((250.0, 425.0, 130.0), executed=False), {}).move)
    assert left == pytest.approx((20.0, 0.0, 0.0), abs=1e-4)  # heading -y, its left is +x
    right = np.array(pol.act(_obs((250.0, 425.0, 130.0), executed=False), {}).move)
    assert right == pytest.approx((-20.0, 0.0, 0.0), abs=1e-4)
    direct = np.array(pol.act(_obs((250.0, 425.0, 130.0)), {}).move)
    assert direct == pytest.approx((0.0, -20.0, 0.0), abs=1e-4)
    dead = pol.act(_obs((900.0, 800.0, 100.0), alive=False), {})
    assert dead.index == HOVER_INDEX and dead.move is None and pol.telemetry(_obs(target)) is None


def _fly(s: sc.Scenario, seeds, steps, start=None):
    """The evaluator's batch: positions, executed flags and energies of every step."""
    world = World(s.world, seeds=seeds)
    batch = BatchedSpread(len(seeds), world.U, s.agent)
    info = world.reset()
    if start is not None:
        info = world.set_positions(uav_pos=start)
    out = [(info.pos.copy(), info.executed.copy(), info.energy.copy())]
    for _ in range(steps):
        info = world.step(batch(info))
        out.append((info.pos.copy(), info.executed.copy(), info.energy.copy()))
    return world, out[1:], out[0][0]


@pytest.mark.parametrize("altitude", ["100", "130"])
def test_every_uav_reaches_its_target_and_then_hovers_at_hover_energy(altitude):
    s = spread(*FEW_USERS, f"spread.altitude={altitude}")
    world, steps, prev = _fly(s, list(range(40)), 150)
    target = spread_targets(8, s.agent)
    refused = sum(int((~ex).sum()) for _, ex, _ in steps)
    assert refused > 0  # some UAVs met on the way: the detours were flown, and they arrived
    arrived = np.full((40, 8), -1)
    for t, (pos, _, energy) in enumerate(steps):
        d = pos - prev  # every step within the world's limits
        assert np.hypot(d[..., 0], d[..., 1]).max() <= s.world.uavs.xy_step
        assert np.abs(d[..., 2]).max() <= s.world.uavs.z_step
        there = np.linalg.norm(pos - target, axis=-1) < ARRIVED_M
        assert (there | (arrived < 0)).all()  # once there, it stays
        assert (energy[arrived >= 0] == world.hover_energy).all()  # and spends a hover's
        arrived[there & (arrived < 0)] = t
        prev = pos
    assert (arrived >= 0).all() and arrived.max() < 120


def test_a_uav_goes_round_one_hovering_on_its_line():
    s = spread(*FEW_USERS)
    target = spread_targets(8, s.agent)
    start = target.copy()
    start[0] = (950.0, 125.0, 100.0)  # UAV 1 hovers at (750, 125): right on UAV 0's line
    _, steps, _ = _fly(s, [0], 80, start=start[None])
    ex = np.array([e[0, 0] for _, e, _ in steps])
    assert not ex.all()  # it was refused at UAV 1 ...
    assert np.linalg.norm(steps[-1][0][0] - target, axis=-1).max() < ARRIVED_M  # ... got by


# ------------------------------------------------------------------ the batch is the swarm


def test_the_evaluator_s_batch_is_the_in_process_swarm_s_run_detours_included():
    s0 = spread(*FEW_USERS, "steps=120", "episodes=1")
    _, steps, _ = _fly(s0, list(range(30)), 120)
    seed = next(r for r in range(30) if any((~e[r]).any() for _, e, _ in steps))
    s = spread(*FEW_USERS, "steps=120", "episodes=1", f"seed={seed}")
    run = run_local(s, record_trajectory=True)
    assert sum(p.refused for p in run.policies) == 0  # every one arrived, none refused at the end
    swarm = np.array([p for _, t, p in run.trajectory if t > 0])
    assert swarm.shape == (120, 8, 3)
    assert (swarm == np.array([p[seed] for p, _, _ in steps])).all()  # the same floats
    ev = evaluate(s, None, runs=1, seed=seed, progress=False)
    summary = run.hub.counters.episode_summaries[-1]
    for key in ("energy_efficiency_bits_per_joule", "coverage_pct", "total_energy_j"):
        assert ev[key] == summary[key], key
    assert ev["overhead_payload_bits"] == run.ledger.totals()["payload_bits"] == 0


# ------------------------------------------------------------------ a floor above hover and random


def _ee(method: str, runs: int, overrides: list[str]) -> tuple[float, float, list[float]]:
    ev = evaluate(sc.load("paper-gmm", [f"method={method}", *overrides]), None, runs=runs,
                  seed=1_000_000, progress=False)  # fmt: skip
    key = "energy_efficiency_bits_per_joule"
    return ev[key], ev[f"{key}_ci95"], ev["per_run_energy_efficiency"]


def test_spread_beats_hover_and_random_on_energy_efficiency_over_seeded_runs():
    few = [*FEW_USERS, "steps=300"]
    ee = {m: _ee(m, 8, few) for m in ("spread", "hover", "random")}
    for other in ("hover", "random"):
        assert ee["spread"][0] - ee["spread"][1] > ee[other][0] + ee[other][1], other
        # paired: the same runs, and spread ahead on most of them
        wins = sum(a > b for a, b in zip(ee["spread"][2], ee[other][2], strict=True))
        assert wins >= 7, (other, wins)


@pytest.mark.slow
def test_spread_beats_hover_and_random_at_8_uavs_over_1500_steps():
    ee = {m: _ee(m, 3, []) for m in ("spread", "hover", "random")}  # the paper's world
    for other in ("hover", "random"):
        assert ee["spread"][0] - ee["spread"][1] > ee[other][0] + ee[other][1], (other, ee)


# ------------------------------------------------------------------ the command line


def _run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [SKYCELL, *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT,
        stdin=subprocess.DEVNULL,
    )  # fmt: skip


def test_eval_and_simulate_fly_spread_from_the_cli_on_the_same_runs(tmp_path):
    small = ["--scenario", "paper-gmm", "--steps", "60", "--set", "users.0.count=40",
             "--set", "users.1.count=40"]  # fmt: skip
    r = _run("eval", "--method", "spread", "--runs", "2", "--eval-seed", "7", *small,
             "--summary-json", str(tmp_path / "e.json"))  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    ev = json.loads((tmp_path / "e.json").read_text())
    assert ev["method"] == "spread" and ev["runs"] == 2 and ev["seed"] == 7
    r = _run("simulate", "--policy", "spread", "--runs", "2", "--seed", "7", *small,
             "--summary-json", str(tmp_path / "s.json"))  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    sim = json.loads((tmp_path / "s.json").read_text())
    assert sim["energy_efficiency_bits_per_joule"] == ev["energy_efficiency_bits_per_joule"] > 0
    bad = _run("eval", "--method", "spread", "--set", "spread.grid=[2,3]", *small)
    errors = [ln for ln in bad.stderr.splitlines() if "error:" in ln]
    assert bad.returncode == 2 and "Traceback" not in bad.stderr and len(errors) == 1
    assert "agent.spread.grid" in errors[0] and "more UAVs than places" in errors[0]


@pytest.mark.slow
def test_up_flies_spread_over_zenoh(tmp_path):
    r = _run("up", "--transport", "zenoh", "--method", "spread", "--agents", "4", "--steps",
             "30", "--no-log", "--quiet", "--set", "users.0.count=30", "--set",
             "users.1.count=30", "--summary-json", str(tmp_path / "up.json"))  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads((tmp_path / "up.json").read_text())
    assert (out["method"], out["agents"], out["steps"]) == ("spread", 4, 30)
    assert out["overhead_payload_bits"] == 0 and out["energy_efficiency_bits_per_joule"] > 0
