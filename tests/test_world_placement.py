"""Where users stand (docs/MODEL.md, Ground users), including the real Drumcondra file when it is
present."""

from __future__ import annotations

import numpy as np
import pytest
from _world_helpers import DRUMCONDRA

from skycell.hub.config import AreaConfig, UserGroup, WorldConfig
from skycell.hub.placement import load_csv_positions, place_group
from skycell.hub.rng import RunRNG
from skycell.hub.world import World
from skycell.protocol.config import ConfigError

needs_file = pytest.mark.skipif(
    not DRUMCONDRA.is_file(), reason=f"Drumcondra bins file not present at {DRUMCONDRA}"
)


@needs_file
def test_drumcondra_csv():
    g = UserGroup(count=126, placement="csv", csv_path=str(DRUMCONDRA), csv_fit="scale")
    xy = load_csv_positions(g, AreaConfig())
    assert xy.shape == (126, 2)
    np.testing.assert_allclose(xy.min(axis=0), 0.0, atol=1e-9)
    np.testing.assert_allclose(xy.max(axis=0), 1000.0, atol=1e-9)
    raw = np.loadtxt(DRUMCONDRA, delimiter=",", skiprows=1)
    g2 = UserGroup(count=50, placement="csv", csv_path=str(DRUMCONDRA), csv_fit="none")
    np.testing.assert_allclose(load_csv_positions(g2, AreaConfig()), raw[:50])
    cfg = WorldConfig(users=[g, UserGroup(count=74), UserGroup(count=200, placement="blocks")])
    info = World(cfg, [0, 1]).reset()
    np.testing.assert_array_equal(info.user_pos[0, :126], info.user_pos[1, :126])
    with pytest.raises(ConfigError) as e:
        load_csv_positions(
            UserGroup(count=127, placement="csv", csv_path=str(DRUMCONDRA)), AreaConfig()
        )
    assert e.value.field == "count" and str(DRUMCONDRA) in str(e.value)


def test_bad_csv_names_field_and_file(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("x,z\n1,2\n3,4\n")
    with pytest.raises(ConfigError) as e:
        load_csv_positions(UserGroup(count=2, placement="csv", csv_path=str(p)), AreaConfig())
    assert e.value.field == "csv_path" and "bad.csv" in str(e.value)
    assert "x,y" in str(e.value)
    with pytest.raises(ConfigError) as e:
        load_csv_positions(
            UserGroup(count=2, placement="csv", csv_path=str(tmp_path / "no.csv")), AreaConfig()
        )
    assert e.value.field == "csv_path"
    q = tmp_path / "out.csv"
    q.write_text("x,y\n1,2\n3000,4\n")
    with pytest.raises(ConfigError) as e:
        load_csv_positions(UserGroup(count=2, placement="csv", csv_path=str(q)), AreaConfig())
    assert e.value.field == "csv_fit"
    clipped = load_csv_positions(
        UserGroup(count=2, placement="csv", csv_path=str(q), csv_fit="clip"), AreaConfig()
    )
    np.testing.assert_allclose(clipped, [[1, 2], [1000, 4]])


def test_latlon_projection(tmp_path):
    p = tmp_path / "ll.csv"
    p.write_text("lat,lon\n53.3700,-6.2600\n53.3709,-6.2600\n53.3700,-6.2585\n")
    xy = load_csv_positions(
        UserGroup(
            count=3,
            placement="csv",
            csv_path=str(p),
            csv_fit="none",
            csv_origin_lat=53.3700,
            csv_origin_lon=-6.2600,
        ),
        AreaConfig(),
    )
    np.testing.assert_allclose(xy[0], [0, 0], atol=1e-6)
    assert xy[1, 1] == pytest.approx(100.07, abs=0.05)  # 0.0009 deg of latitude
    assert xy[2, 0] == pytest.approx(0.0015 * np.pi / 180 * 6_371_000 * np.cos(np.radians(53.37)))
    scaled = load_csv_positions(
        UserGroup(count=3, placement="csv", csv_path=str(p), csv_fit="scale"), AreaConfig()
    )
    np.testing.assert_allclose(scaled.min(axis=0), 0) and np.testing.assert_allclose(
        scaled.max(axis=0), 1000
    )


def test_blocks_and_clusters_inside():
    area = AreaConfig()
    rng = RunRNG([1, 2])
    xy = place_group(UserGroup(count=202, placement="blocks"), area, rng, 0, 5)
    quad = (xy[..., 0] > 500).astype(int) + 2 * (xy[..., 1] > 500)
    for r in range(2):
        np.testing.assert_array_equal(np.bincount(quad[r], minlength=4), [51, 51, 50, 50])
    centres = np.array([[250, 250], [750, 250], [250, 750], [750, 750]])
    assert (np.abs(xy - centres[quad]) <= 100.0).all()  # 200 m blocks
    c = place_group(
        UserGroup(count=300, placement="clusters", clusters=3, cluster_sigma=30.0), area, rng, 0, 6
    )
    assert (c >= 0).all() and (c <= 1000).all()
