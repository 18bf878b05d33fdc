"""`skycell channel-map`: what the channel model makes of a placement of UAVs.

A picture of the SINR (dB) of the strongest link over the area, with the served / unserved
boundary at gamma_th, for a placement of hovering UAVs; one panel per channel model with
`--compare`; and with `--sweep` the coverage of the same placement flown at each altitude of a
range, per model (the numbers docs/MODEL.md quotes). Coverage is given two ways: of the area
(a grid of points) and of the scenario's users at their episode-0 positions.

The default placement is a centroidal Voronoi tessellation of the area for the scenario's
number of UAVs (Lloyd's algorithm on a fixed grid, from a Halton start: deterministic, no
seed): a good spread placement, the kind a planner would choose for uniform demand.

Everything goes through the world's own channel code (hub/channel.py), so what the picture
shows is what the agents fly in.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from skycell.hub import channel as ch
from skycell.hub.config import AreaConfig, ChannelConfig
from skycell.protocol.config import ConfigError

MODELS = ("a2g", "los", "disk")


def _halton(i: int, base: int) -> float:
    f, r = 1.0, 0.0
    while i > 0:
        f /= base
        r += f * (i % base)
        i //= base
    return r


def spread_placement(n: int, area: AreaConfig, altitude: float, iters: int = 60) -> np.ndarray:
    """(n, 3) UAV positions: Lloyd's centroidal Voronoi tessellation of the area, hovering at
    `altitude`."""
    g = 80
    gx, gy = np.meshgrid(
        (np.arange(g) + 0.5) / g * area.width, (np.arange(g) + 0.5) / g * area.height
    )
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    c = np.array(
        [[_halton(i + 1, 2) * area.width, _halton(i + 1, 3) * area.height] for i in range(n)]
    )
    for _ in range(iters):
        d = ((pts[:, None, :] - c[None, :, :]) ** 2).sum(axis=2)
        owner = d.argmin(axis=1)
        for j in range(n):
            mine = pts[owner == j]
            if len(mine):
                c[j] = mine.mean(axis=0)
    return np.concatenate([c, np.full((n, 1), float(altitude))], axis=1)


def read_placement(path: str | Path, altitude: float | None) -> np.ndarray:
    """(n, 3) positions from a CSV with columns x,y[,h] (metres) or a JSON list of [x, y, h];
    a missing h takes --altitude."""
    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError("--placement", str(p), f"cannot be read as text ({exc})") from None
    rows: list[list[float]] = []
    try:
        if p.suffix.lower() == ".json":
            rows = [[float(v) for v in r] for r in json.loads(text)]
        else:
            reader = csv.DictReader(text.splitlines())
            if not reader.fieldnames or not {"x", "y"} <= set(reader.fieldnames):
                raise ConfigError(
                    "--placement", str(p), "a CSV needs a header with columns x,y and maybe h"
                )
            for r in reader:
                rows.append(
                    [float(r["x"]), float(r["y"])] + ([float(r["h"])] if r.get("h") else [])
                )
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:  # JSONDecodeError is a ValueError
        raise ConfigError(
            "--placement", str(p), f"holds a value that is not a number ({exc})"
        ) from None
    out = []
    for i, r in enumerate(rows):
        if len(r) == 2:
            if altitude is None:
                raise ConfigError("--placement", str(p), f"row {i + 1} has no h: give --altitude")
            r = [*r, altitude]
        if len(r) != 3 or not all(math.isfinite(v) for v in r):
            raise ConfigError("--placement", str(p), f"row {i + 1} is not x, y, h in metres")
        out.append(r)
    if not out:
        raise ConfigError("--placement", str(p), "holds no UAV positions")
    return np.array(out, dtype=np.float64)


def _constants(cfg: ChannelConfig) -> ch.ChannelConstants:
    if cfg.sample_los:
        raise ConfigError(
            "channel.sample_los",
            True,
            "channel-map shows the mean path loss; sampled LoS is a property of a seeded run "
            "(drop --set channel.sample_los=true)",
        )
    cfg.validate()
    return ch.ChannelConstants.from_config(cfg)


def served(cfg: ChannelConfig, pos: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(SINR of the strongest link in dB, served flag) at points xy (n, 2) for hovering UAVs
    pos (U, 3); the disk model's SINR is that of the covering UAV (or -inf uncovered)."""
    k = _constants(cfg)
    res = ch.compute_channel(xy[None], pos[None], np.ones((1, len(pos)), bool), k)
    return ch.gain_to_sinr_db(res.sinr[0].astype(np.float64)), res.serving[0] >= 0


def coverage(cfg: ChannelConfig, pos: np.ndarray, xy: np.ndarray) -> float:
    return float(served(cfg, pos, xy)[1].mean())


def area_grid(area: AreaConfig, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    xs = (np.arange(n) + 0.5) / n * area.width
    ys = (np.arange(n) + 0.5) / n * area.height
    gx, gy = np.meshgrid(xs, ys)
    return xs, ys, np.stack([gx.ravel(), gy.ravel()], axis=1)


def variant(cfg: ChannelConfig, model: str) -> ChannelConfig:
    """The scenario's channel with another model (environment, powers, flags kept)."""
    from dataclasses import replace

    return replace(cfg, model=model)


def sweep_altitudes(
    cfg: ChannelConfig,
    pos_xy: np.ndarray,
    altitudes: np.ndarray,
    points: np.ndarray,
    users: np.ndarray,
    models: tuple[str, ...],
) -> dict[str, dict[str, list[float]]]:
    """Per model, coverage (%) of the area points and of the users at each altitude."""
    out: dict[str, dict[str, list[float]]] = {}
    for m in models:
        c = variant(cfg, m)
        area_cov, user_cov = [], []
        for h in altitudes:
            pos = np.concatenate([pos_xy, np.full((len(pos_xy), 1), h)], axis=1)
            area_cov.append(100 * coverage(c, pos, points))
            user_cov.append(100 * coverage(c, pos, users))
        out[m] = {"area_pct": area_cov, "users_pct": user_cov}
    return out


def _parse_range(text: str) -> np.ndarray:
    try:
        lo, hi, step = (float(v) for v in text.split(":"))
    except ValueError:
        raise ConfigError("--sweep", text, "LOW:HIGH:STEP in metres, e.g. 50:300:25") from None
    if not (0 < lo <= hi and step > 0):
        raise ConfigError("--sweep", text, "needs 0 < LOW <= HIGH and STEP > 0")
    return np.arange(lo, hi + 1e-9, step)


def plot_maps(
    panels: list[dict[str, Any]], area: AreaConfig, threshold_db: float, out: str | Path
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(panels)
    fig, axes = plt.subplots(1, n, figsize=(5.6 * n, 5.0), squeeze=False)
    for ax, p in zip(axes[0], panels, strict=True):
        img = np.clip(p["sinr_db"], -10.0, 40.0)
        im = ax.imshow(
            img,
            origin="lower",
            extent=(0, area.width, 0, area.height),
            cmap="viridis",
            vmin=-10,
            vmax=40,
        )
        ax.contour(p["xs"], p["ys"], p["served"].astype(float), levels=[0.5], colors="white")
        pos = p["pos"]
        ax.scatter(pos[:, 0], pos[:, 1], marker="^", c="red", edgecolors="black", s=60)
        for x, y, h in pos:
            ax.annotate(
                f"{h:.0f} m",
                (x, y),
                textcoords="offset points",
                xytext=(4, 4),
                fontsize=7,
                color="white",
            )
        if p.get("users") is not None:
            u = p["users"]
            ax.scatter(u[:, 0], u[:, 1], s=3, c="white", alpha=0.5)
        ax.set_title(
            f"{p['label']}\n{p['area_pct']:.1f} % of the area, "
            f"{p['users_pct']:.1f} % of users served",
            fontsize=10,
        )
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="SINR of the strongest link (dB)")
    fig.suptitle(f"white line: SINR = gamma_th = {threshold_db:g} dB (served inside)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def plot_sweep(
    sweep: dict[str, dict[str, list[float]]], altitudes: np.ndarray, out: str | Path
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for m, v in sweep.items():
        (line,) = ax.plot(altitudes, v["users_pct"], marker="o", label=f"{m}: scenario users")
        ax.plot(altitudes, v["area_pct"], ls="--", color=line.get_color(), label=f"{m}: area")
    ax.set_xlabel("altitude of every UAV (m)")
    ax.set_ylabel("served (%)")
    ax.set_title("Coverage of a hovering spread placement vs altitude")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> dict[str, Any]:
    from skycell.hub.world import World
    from skycell.tools import scenario as sc

    overrides = list(args.overrides)
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    s = sc.load(args.scenario, overrides, csv=args.csv)
    w = s.world
    _constants(w.channel)  # refuse what cannot be drawn before any work
    alts = _parse_range(args.sweep) if args.sweep else None
    if args.resolution < 10 or args.resolution > 1000:
        raise ConfigError("--resolution", args.resolution, "must be 10..1000 points a side")
    if args.altitude is not None and not (w.area.h_min <= args.altitude <= w.area.h_max):
        raise ConfigError(
            "--altitude", args.altitude, f"must be within [{w.area.h_min}, {w.area.h_max}] m"
        )
    if args.placement:
        pos = read_placement(args.placement, args.altitude)
    else:
        h = args.altitude if args.altitude is not None else w.uavs.initial_altitude
        pos = spread_placement(w.uavs.count, w.area, h)
    users = World(w, [s.seed]).reset().user_pos[0]
    xs, ys, pts = area_grid(w.area, args.resolution)
    models = MODELS if args.compare else (w.channel.model,)
    summary: dict[str, Any] = {
        "scenario": s.name,
        "placement": pos.tolist(),
        "threshold_db": w.channel.sinr_threshold_db,
        "models": {},
    }
    panels = []
    for m in models:
        c = variant(w.channel, m)
        sinr_db, ok = served(c, pos, pts)
        users_pct = 100 * coverage(c, pos, users)
        area_pct = 100 * float(ok.mean())
        label = m + (f" ({c.environment})" if m == "a2g" else "")
        if not c.interference:
            label += ", interference-free"
        summary["models"][m] = {"area_pct": area_pct, "users_pct": users_pct}
        shape = (len(ys), len(xs))
        panels.append(
            {
                "label": label,
                "sinr_db": sinr_db.reshape(shape),
                "served": ok.reshape(shape),
                "xs": xs,
                "ys": ys,
                "pos": pos,
                "users": users,
                "area_pct": area_pct,
                "users_pct": users_pct,
            }
        )
        print(f"{label:<28} {area_pct:5.1f} % of the area, {users_pct:5.1f} % of users served")
    if args.out:
        plot_maps(panels, w.area, w.channel.sinr_threshold_db, args.out)
        print(f"map: {args.out}")
    if alts is not None:
        sw = sweep_altitudes(w.channel, pos[:, :2], alts, pts, users, models)
        summary["sweep"] = {"altitudes": alts.tolist(), **sw}
        print()
        print("| model | " + " | ".join(f"{h:.0f} m" for h in alts) + " | best |")
        print("| --- |" + " ---: |" * (len(alts) + 1))
        for m, v in sw.items():
            best = alts[int(np.argmax(v["users_pct"]))]
            print(
                f"| {m} (users) | "
                + " | ".join(f"{x:.1f}" for x in v["users_pct"])
                + f" | {best:.0f} m |"
            )
            print(f"| {m} (area) | " + " | ".join(f"{x:.1f}" for x in v["area_pct"]) + " | |")
        if args.out:
            out = Path(args.out)
            sweep_png = out.with_name(out.stem + "-altitude.png")
            plot_sweep(sw, alts, sweep_png)
            print(f"coverage vs altitude: {sweep_png}")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def register(sub: Any) -> None:
    p = sub.add_parser(
        "channel-map",
        help="SINR over the area for a placement of hovering UAVs, per channel model",
    )
    p.add_argument("--scenario", default="paper-gmm", help="a shipped scenario or a TOML file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--csv", default=None, help="real user positions for csv user groups")
    p.add_argument("--seed", type=int, default=None, help="the users' placement seed")
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--placement",
        default=None,
        metavar="FILE",
        help="UAV positions: CSV x,y[,h] or JSON [[x, y, h], ...] (default: a spread placement)",
    )
    p.add_argument(
        "--altitude", type=float, default=None, help="altitude of the spread placement (m)"
    )
    p.add_argument("--compare", action="store_true", help="one panel per model: a2g, los, disk")
    p.add_argument(
        "--sweep",
        default=None,
        metavar="LOW:HIGH:STEP",
        help="also tabulate and plot coverage vs altitude (e.g. 50:300:25)",
    )
    p.add_argument("--resolution", type=int, default=200, help="grid points a side")
    p.add_argument("--out", default=None, metavar="PNG", help="write the map here")
    p.add_argument("--json", default=None, metavar="PATH", help="write the figures as JSON")
    p.set_defaults(func=lambda a: (run(a), 0)[1])
