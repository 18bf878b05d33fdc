"""Where users stand at an episode start (docs/MODEL.md, Ground users).

- uniform: U(area).
- clusters: `clusters` centres uniform in the area, each user joins cluster (i mod clusters),
  offset N(0, cluster_sigma^2) per axis, clipped into the area.
- blocks: four blocks, one per quadrant, of count/4 users each (the first count mod 4 blocks get
  one more). A block is a square of side 0.2 x the area side (200 m by default) centred in its
  quadrant, users uniform inside: dense hot spots that a fleet must find, as in the authors' code.
- csv: fixed positions from a file, the same in every run and episode (the file is the data).

Random placements draw from the run's counter-based stream (hub/rng.py), so they depend only on
the run seed, the episode and the group.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from skycell.hub.config import AreaConfig, UserGroup
from skycell.hub.rng import RunRNG, box_muller
from skycell.protocol.config import ConfigError

BLOCK_SIDE_FRACTION = 0.2
EARTH_RADIUS_M = 6_371_000.0


def place_group(
    group: UserGroup,
    area: AreaConfig,
    rng: RunRNG,
    episode: int,
    stream: int,
    base_dir: Path | None = None,
) -> np.ndarray:
    """(R, count, 2) positions in metres for one user group."""
    n, R = group.count, rng.R
    W, H = area.width, area.height
    if n == 0:
        return np.zeros((R, 0, 2))
    if group.placement == "uniform":
        u = rng.uniform(episode, stream, 0, 2 * n).reshape(R, n, 2)
        return u * np.array([W, H])
    if group.placement == "clusters":
        k = group.clusters
        c = rng.uniform(episode, stream, 0, 2 * k).reshape(R, k, 2) * np.array([W, H])
        u = rng.uniform(episode, stream, 1, 2 * n).reshape(R, n, 2)
        z0, z1 = box_muller(u[..., 0], u[..., 1])
        centre = c[:, np.arange(n) % k, :]
        xy = centre + group.cluster_sigma * np.stack([z0, z1], axis=-1)
        return np.clip(xy, 0.0, [W, H])
    if group.placement == "blocks":
        sizes = [n // 4 + (1 if b < n % 4 else 0) for b in range(4)]
        block = np.repeat(np.arange(4), sizes)
        centres = np.array([[0.25, 0.25], [0.75, 0.25], [0.25, 0.75], [0.75, 0.75]]) * [W, H]
        side = BLOCK_SIDE_FRACTION * np.array([W, H])
        u = rng.uniform(episode, stream, 0, 2 * n).reshape(R, n, 2)
        return centres[block] + (u - 0.5) * side
    if group.placement == "csv":
        xy = load_csv_positions(group, area, base_dir)
        return np.broadcast_to(xy, (R, n, 2)).copy()
    raise ConfigError("placement", group.placement, "one of 'uniform', 'clusters', 'blocks', 'csv'")


def _resolve(path: str, base_dir: Path | None) -> Path:
    p = Path(path).expanduser()
    if not p.is_absolute() and base_dir is not None:
        p = base_dir / p
    return p


def load_csv_positions(
    group: UserGroup, area: AreaConfig, base_dir: Path | None = None
) -> np.ndarray:
    """(count, 2) metres from `group.csv_path`, fitted into the area as `csv_fit` says."""
    path = _resolve(group.csv_path, base_dir)
    if not path.is_file():
        raise ConfigError("csv_path", str(path), "file not found")
    try:
        with path.open(newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            cols = [c.strip() for c in (reader.fieldnames or [])]
            rows = [{k.strip(): v for k, v in row.items() if k is not None} for row in reader]
    except UnicodeDecodeError as exc:
        raise ConfigError(
            "csv_path", str(path), f"is not a CSV text file (UTF-8): byte "
            f"0x{exc.object[exc.start]:02x} at offset {exc.start}",
        ) from None  # fmt: skip
    except csv.Error as exc:  # a NUL byte, a field past the size limit
        raise ConfigError("csv_path", str(path), f"is not a readable CSV file: {exc}") from None
    pairs = (("x", "y"), ("x_norm", "y_norm"), ("lat", "lon"))
    found = next((p for p in pairs if p[0] in cols and p[1] in cols), None)
    if found is None:
        raise ConfigError(
            "csv_path",
            str(path),
            f"needs columns x,y or x_norm,y_norm (metres) or lat,lon (degrees); has {cols}",
        )
    try:
        a = np.array([float(r[found[0]]) for r in rows])
        b = np.array([float(r[found[1]]) for r in rows])
    except (TypeError, ValueError) as exc:
        raise ConfigError("csv_path", str(path), f"non-numeric value in {found}: {exc}") from None
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ConfigError("csv_path", str(path), f"non-finite value in columns {found}")
    if group.count > len(a):
        raise ConfigError(
            "count", group.count, f"at most the {len(a)} rows of {path} (placement 'csv')"
        )
    if found[0] == "lat":
        lat0, lon0 = group.csv_origin_lat, group.csv_origin_lon
        if lat0 == 0.0 and lon0 == 0.0:
            lat0, lon0 = float(np.mean(a)), float(np.mean(b))
        x = np.radians(b - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
        y = np.radians(a - lat0) * EARTH_RADIUS_M
    else:
        x, y = a, b
    # Fit on the whole file (its extent is the data's frame), then take the first rows.
    xy = _fit(np.stack([x, y], axis=-1), group, area, path)
    return xy[: group.count]


def _fit(xy: np.ndarray, group: UserGroup, area: AreaConfig, path: Path) -> np.ndarray:
    size = np.array([area.width, area.height])
    if group.csv_fit == "scale":
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        span = np.where(hi > lo, hi - lo, 1.0)
        out = (xy - lo) / span * size
        return np.where(hi > lo, out, size / 2)
    if group.csv_fit == "clip":
        return np.clip(xy, 0.0, size)
    outside = (xy < 0) | (xy > size)
    if outside.any():
        i = int(np.flatnonzero(outside.any(axis=1))[0])
        raise ConfigError(
            "csv_fit",
            group.csv_fit,
            f"row {i} of {path} ({xy[i, 0]:.1f}, {xy[i, 1]:.1f}) m lies outside the "
            f"{area.width} x {area.height} m area; use 'scale' or 'clip'",
        )
    return xy
