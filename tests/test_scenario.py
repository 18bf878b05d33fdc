"""Scenario files: shipped ones load, overrides land where they should, bad input is named."""

from __future__ import annotations

from pathlib import Path

import pytest

from skycell.protocol.config import ConfigError
from skycell.tools import scenario as sc

SHARED_CSV = Path(__file__).resolve().parents[2] / "shared" / "data" / "drumcondra_bins_126.csv"


@pytest.mark.parametrize("name", ["paper-gmm", "paper-rw", "paper-rwp", "paper-static"])
def test_shipped_paper_scenarios_load_with_spec_defaults(name):
    s = sc.load(name)
    assert s.name == name
    w = s.world
    assert w.uavs.count == 8 and w.n_users == 400
    assert (w.area.width, w.area.height, w.area.h_min, w.area.h_max) == (1000, 1000, 50, 300)
    assert w.steps == 1500 and s.episodes == 250
    mobile = [g.mobility for g in w.users if g.mobility != "static"]
    expected = {"paper-gmm": ["gmm"], "paper-rw": ["rw"], "paper-rwp": ["rwp"]}.get(name, [])
    assert mobile == expected
    # the agents' normalisers follow the world: e_ref = the largest step energy, a 10 m
    # climb under zeng2019 (dt P(0) + m g zs)
    assert s.agent.state.e_ref == pytest.approx(1738.08, abs=0.01)
    assert (w.channel.model, w.channel.environment) == ("a2g", "urban")
    assert w.channel.interference and not w.channel.sample_los
    assert s.agent.ddqn.episodes == s.episodes


def test_paper_as_printed_is_paper_gmm_with_the_printed_equations():
    printed, gmm = sc.load("paper-as-printed"), sc.load("paper-gmm")
    assert printed.world.channel.model == "los" and printed.world.energy.model == "paper-eq5"
    printed.world.channel.model, printed.world.energy.model = "a2g", "zeng2019"
    assert printed.world == gmm.world
    assert printed.agent.ddqn == gmm.agent.ddqn


def test_every_shipped_scenario_is_listed():
    names = sc.available()
    for required in (
        "paper-gmm",
        "paper-rw",
        "paper-rwp",
        "paper-static",
        "dublin",
        "paper-as-printed",
    ):
        assert required in names


def test_override_reaches_world_and_agent_sections():
    s = sc.load(
        "paper-gmm",
        ["uavs.count=12", "ddqn.lr=3e-4", "steps=40", "seed=7", "energy.model=paper-eq5"],
    )
    assert s.world.uavs.count == 12
    assert s.agent.ddqn.lr == pytest.approx(3e-4)
    assert s.world.steps == 40 and s.seed == 7
    # e_ref is derived again after the override: paper-eq5's largest is P(20) = 598.72 W
    assert s.agent.state.e_ref == pytest.approx(598.72, abs=0.01)


def test_override_of_a_user_group_by_index():
    s = sc.load("paper-gmm", ["users.1.mobility=rw"])
    assert s.world.users[1].mobility == "rw"


def test_unknown_key_is_an_error_naming_it():
    with pytest.raises(ConfigError) as e:
        sc.load("paper-gmm", ["uavs.cuont=3"])
    assert "world.uavs.cuont" in str(e.value) and "count" in str(e.value)


def test_bad_value_names_field_value_and_allowed(tmp_path):
    with pytest.raises(ConfigError) as e:
        sc.load("paper-gmm", ["channel.model=fancy"])
    msg = str(e.value)
    assert "world.channel.model" in msg and "fancy" in msg and "'a2g'" in msg
    with pytest.raises(ConfigError) as e:
        sc.load("paper-gmm", ["uavs.count=0"])
    assert "world.uavs.count" in str(e.value) and "1..1000" in str(e.value)
    with pytest.raises(ConfigError) as e:
        sc.load("paper-gmm", ["area.h_max=10"])
    assert "world.area.h_max" in str(e.value)


def test_bad_file_is_named(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[world\nsteps = 3\n")
    with pytest.raises(ConfigError) as e:
        sc.load(str(bad))
    assert "bad.toml" in str(e.value) and "TOML" in str(e.value)
    wrong = tmp_path / "wrong.toml"
    wrong.write_text('[world]\nsteps = "many"\n')
    with pytest.raises(ConfigError) as e:
        sc.load(str(wrong))
    assert "world.steps" in str(e.value) and "whole number" in str(e.value)
    assert "wrong.toml" in str(e.value)


def test_unknown_scenario_name_lists_the_shipped_ones():
    with pytest.raises(ConfigError) as e:
        sc.load("no-such-scenario")
    assert "paper-gmm" in str(e.value)


def test_a_scenario_round_trips_through_its_dict():
    s = sc.load("paper-rwp", ["uavs.count=5"])
    again = sc.load(data=s.to_dict())
    assert again == s


def test_dublin_reads_the_real_positions_by_path():
    if not SHARED_CSV.is_file():
        pytest.skip(
            "needs ../shared/data/drumcondra_bins_126.csv beside the repository "
            "(CI has it; a user's own clone passes --csv PATH instead)"
        )
    s = sc.load("dublin")
    csv_groups = [g for g in s.world.users if g.placement == "csv"]
    assert len(csv_groups) == 1 and csv_groups[0].count == 126
    assert Path(csv_groups[0].csv_path) == SHARED_CSV.resolve()
    assert s.world.n_users == 400


def test_csv_flag_replaces_the_path_and_needs_a_csv_group(tmp_path):
    f = tmp_path / "pts.csv"
    f.write_text("x,y\n1,2\n")
    s = sc.load("dublin", csv=str(f))
    assert [g.csv_path for g in s.world.users if g.placement == "csv"] == [str(f.resolve())]
    with pytest.raises(ConfigError) as e:
        sc.load("paper-gmm", csv=str(f))
    assert "--csv" in str(e.value)


@pytest.mark.parametrize(
    ("override", "field", "allowed"),
    [
        ("channel.model=sinr", "world.channel.model", "'a2g', 'los', 'disk'"),
        ("channel.environment=lunar", "world.channel.environment", "'highrise-urban'"),
        ("channel.carrier_hz=0", "world.channel.carrier_hz", "> 0"),
        ("channel.carrier_hz=-1e9", "world.channel.carrier_hz", "> 0"),
        ("channel.sample_los=yes", "world.channel.sample_los", "true or false"),
        ("energy.mass_kg=-1", "world.energy.mass_kg", ">= 0"),
    ],
)
def test_bad_world_v2_values_name_the_field(override, field, allowed):
    with pytest.raises(ConfigError) as e:
        sc.load("paper-gmm", [override])
    assert field in str(e.value) and allowed in str(e.value)


def test_sample_los_with_another_model_is_refused():
    with pytest.raises(ConfigError) as e:
        sc.load("paper-gmm", ["channel.model=disk", "channel.sample_los=true"])
    assert "world.channel.sample_los" in str(e.value) and "'a2g'" in str(e.value)
