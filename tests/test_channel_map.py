"""`skycell channel-map`: the picture and the coverage figures come from the world's channel."""

from __future__ import annotations

import json

import numpy as np
import pytest

from skycell.hub import channel as ch
from skycell.hub.config import AreaConfig, ChannelConfig
from skycell.tools.cli import main
from skycell.tools.diagnose.channel_map import spread_placement


def test_spread_placement_is_deterministic_spread_and_inside():
    area = AreaConfig()
    a, b = spread_placement(8, area, 100.0), spread_placement(8, area, 100.0)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (8, 3) and (a[:, 2] == 100.0).all()
    assert (a[:, :2] > 0).all() and (a[:, :2] < 1000).all()
    d = np.linalg.norm(a[:, None, :2] - a[None, :, :2], axis=-1) + np.eye(8) * 1e9
    assert d.min() > 200.0  # spread: no two UAVs crowd together


def test_map_and_figures_from_the_cli(tmp_path, capsys):
    out, js = tmp_path / "map.png", tmp_path / "map.json"
    args = ["channel-map", "--compare", "--resolution", "40", "--sweep", "50:300:50"]
    assert main([*args, "--out", str(out), "--json", str(js)]) == 0
    assert out.stat().st_size > 10_000 and (tmp_path / "map-altitude.png").is_file()
    got = json.loads(js.read_text())
    assert set(got["models"]) == {"a2g", "los", "disk"}
    # the printed figures are the world's channel applied to the placement and the grid
    pos = np.array(got["placement"])
    xs = (np.arange(40) + 0.5) / 40 * 1000
    gx, gy = np.meshgrid(xs, xs)
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    k = ch.ChannelConstants.from_config(ChannelConfig(model="a2g"))
    res = ch.compute_channel(pts[None], pos[None], np.ones((1, 8), bool), k)
    assert got["models"]["a2g"]["area_pct"] == pytest.approx(100 * (res.serving >= 0).mean())
    assert f"{got['models']['a2g']['area_pct']:.1f} % of the area" in capsys.readouterr().out
    sw = got["sweep"]
    a2g, los = np.array(sw["a2g"]["users_pct"]), np.array(sw["los"]["users_pct"])
    assert 0 < int(np.argmax(a2g)) < len(a2g) - 1  # an interior best altitude
    assert int(np.argmax(los)) == 0  # the floor


def test_a_placement_file(tmp_path):
    f = tmp_path / "uavs.csv"
    f.write_text("x,y,h\n250,250,100\n750,750,120\n")
    js = tmp_path / "m.json"
    assert (
        main(["channel-map", "--placement", str(f), "--resolution", "20", "--json", str(js)]) == 0
    )
    got = json.loads(js.read_text())
    assert got["placement"] == [[250, 250, 100], [750, 750, 120]]


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--set", "channel.sample_los=true"], "sample_los"),
        (["--set", "channel.model=fancy"], "'a2g', 'los', 'disk'"),
        (["--set", "channel.environment=lunar"], "'urban'"),
        (["--set", "channel.carrier_hz=0"], "carrier_hz"),
        (["--altitude", "5"], "--altitude"),
        (["--sweep", "300:50:10"], "--sweep"),
    ],
)
def test_bad_input_is_named(extra, needle, capsys, tmp_path):
    out = tmp_path / "m.png"
    assert main(["channel-map", "--resolution", "20", "--out", str(out), *extra]) == 2
    assert needle in capsys.readouterr().err
    assert not out.exists()


def test_a_bad_placement_file_is_named(tmp_path, capsys):
    f = tmp_path / "p.csv"
    f.write_text("a,b\n1,2\n")
    assert main(["channel-map", "--placement", str(f)]) == 2
    assert "x,y" in capsys.readouterr().err
    f.write_bytes(b"\x00\xff\xfe")
    assert main(["channel-map", "--placement", str(f)]) == 2
    assert "--placement" in capsys.readouterr().err


def test_model_facts_measures_the_v2_findings(capsys):
    """`skycell model-facts` prints the energies and GMM figures docs/MODEL.md quotes: the
    v1 rule piles users on the border, v2's keeps them spread."""
    assert main(["model-facts", "--runs", "2", "--steps", "1500"]) == 0
    out = capsys.readouterr().out
    assert "| climb 10 m | 1738.08 | 125.78 | 313.25 |" in out
    assert "| descend 10 m | 168.48 |" in out and "| hover | 168.48 |" in out
    rows = {line.split("|")[1].strip(): line for line in out.splitlines() if line.startswith("| v")}
    v1 = rows["v1: back to the initial heading"].split("|")
    v2 = rows["v2: persists"].split("|")
    assert float(v1[2].strip(" %")) > 30 and float(v1[3].strip(" %")) < 1
    assert float(v2[3].strip(" %")) >= 15 and v2[4].strip() == "no"
