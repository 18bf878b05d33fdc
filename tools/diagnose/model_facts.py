"""`skycell model-facts`: the measured facts docs/MODEL.md quotes about the world model.

Three findings made world model version 2 (docs/MODEL.md, "Why model version 2"); this command
measures each of them with the world's own code, so anyone can check them on their machine:

- step energies of a climb, a descent, a hover and level moves, for zeng2019 (v2) and for the
  level-flight formula fed the 3D speed (v1's reading) and paper-eq5;
- where Gauss-Markov users are after an episode (in the 10 % border band, in the central
  quarter), with v2's persistent edge heading and with v1's fall-back, over several runs;
- coverage of hovering UAVs at a spread placement vs altitude per channel model is
  `skycell channel-map --compare --sweep 50:300:25`.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from typing import Any

import numpy as np

from skycell.hub.config import EnergyConfig, WorldConfig
from skycell.hub.energy import StepEnergy, propulsion_power
from skycell.hub.world import World

MOVES = {
    "hover": (0.0, 0.0, 0.0),
    "climb 10 m": (0.0, 0.0, 10.0),
    "descend 10 m": (0.0, 0.0, -10.0),
    "level 10 m": (10.0, 0.0, 0.0),
    "level 20 m": (20.0, 0.0, 0.0),
}


def step_energies(cfg: EnergyConfig, dt: float = 1.0) -> dict[str, dict[str, float]]:
    """J per step of each move under zeng2019 (v2), zeng2019 fed the 3D speed (v1), and
    paper-eq5."""
    zeng = StepEnergy(dt, replace(cfg, model="zeng2019"))
    eq5 = StepEnergy(dt, replace(cfg, model="paper-eq5"))
    out: dict[str, dict[str, float]] = {}
    for name, m in MOVES.items():
        d = np.array([m])
        v3 = float(np.linalg.norm(d)) / dt
        out[name] = {
            "zeng2019 (v2)": zeng.largest(d),
            "zeng2019, 3D speed (v1)": dt
            * float(propulsion_power(v3, replace(cfg, model="zeng2019"))),
            "paper-eq5": eq5.largest(d),
        }
    return out


def gmm_spread(world: WorldConfig, runs: int, steps: int, persist: bool) -> dict[str, float]:
    """Fractions of the scenario's Gauss-Markov users in the border band (edge_fraction of a
    side) and in the central quarter [W/4, 3W/4] x [H/4, 3H/4] after `steps` steps, over
    `runs` seeded runs, and whether any left the area."""
    cfg = replace(world, steps=max(world.steps, steps + 1))
    cfg.mobility = replace(world.mobility, gmm_edge_persist=persist)
    groups = [g for g in cfg.users if g.mobility == "gmm"]
    if not groups:
        raise ValueError("the scenario has no Gauss-Markov users")
    idx = []
    a = 0
    for g in cfg.users:
        if g.mobility == "gmm":
            idx.extend(range(a, a + g.count))
        a += g.count
    w = World(cfg, list(range(runs)))
    w.reset()
    hover = np.zeros((runs, cfg.uavs.count, 3))
    left = False
    for _ in range(steps):
        xy = w.step(hover).user_pos[:, idx]
        left |= bool((xy < 0).any() or (xy[..., 0] > cfg.area.width).any())
        left |= bool((xy[..., 1] > cfg.area.height).any())
    x, y = xy[..., 0] / cfg.area.width, xy[..., 1] / cfg.area.height
    f = cfg.mobility.gmm_edge_fraction
    band = (x < f) | (x > 1 - f) | (y < f) | (y > 1 - f)
    centre = (x >= 0.25) & (x <= 0.75) & (y >= 0.25) & (y <= 0.75)
    return {"band": float(band.mean()), "centre": float(centre.mean()), "left_area": left}


def report(world: WorldConfig, runs: int, steps: int) -> str:
    lines = [f"### Step energies (J, dt = {world.dt:g} s)", ""]
    en = step_energies(world.energy, world.dt)
    cols = list(next(iter(en.values())))
    lines += ["| move | " + " | ".join(cols) + " |", "| --- |" + " ---: |" * len(cols)]
    for name, row in en.items():
        lines.append(f"| {name} | " + " | ".join(f"{row[c]:.2f}" for c in cols) + " |")
    f = world.mobility.gmm_edge_fraction
    lines += [
        "",
        f"### Gauss-Markov users after {steps} steps ({runs} runs)",
        "",
        f"| edge rule | in the {100 * f:.0f} % border band | in the central quarter | "
        "left the area |",
        "| --- | ---: | ---: | --- |",
    ]
    for persist, name in ((False, "v1: back to the initial heading"), (True, "v2: persists")):
        g = gmm_spread(world, runs, steps, persist)
        lines.append(
            f"| {name} | {100 * g['band']:.1f} % | {100 * g['centre']:.1f} % | "
            f"{'yes' if g['left_area'] else 'no'} |"
        )
    band_area = 1 - (1 - 2 * f) ** 2
    lines += ["", f"(uniform users: {100 * band_area:.0f} % in the band, 25 % in the centre)"]
    return "\n".join(lines)


def register(sub: Any) -> None:
    p = sub.add_parser(
        "model-facts", help="measure the world-model facts docs/MODEL.md quotes (energy, GMM)"
    )
    p.add_argument("--scenario", default="paper-gmm")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--runs", type=int, default=10, help="seeded runs for the GMM figures")
    p.add_argument("--steps", type=int, default=1500, help="steps for the GMM figures")
    p.set_defaults(func=_cmd)


def _cmd(args: argparse.Namespace) -> int:
    from skycell.hub.config import MAX_STEPS
    from skycell.protocol.config import ConfigError
    from skycell.tools import scenario as sc
    from skycell.tools.args import MAX_RUNS

    if not 1 <= args.runs <= MAX_RUNS:
        raise ConfigError("--runs", args.runs, f"must be 1..{MAX_RUNS}")
    if not 1 <= args.steps <= MAX_STEPS:
        raise ConfigError("--steps", args.steps, f"must be 1..{MAX_STEPS}")
    s = sc.load(args.scenario, args.overrides)
    try:
        print(report(s.world, args.runs, args.steps))
    except ValueError as exc:
        raise ConfigError("--scenario", args.scenario, str(exc)) from None
    return 0
