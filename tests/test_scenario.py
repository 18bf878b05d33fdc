"""Scenario files: shipped ones load, overrides land where they should, bad input is named."""

from __future__ import annotations

from pathlib import Path

import pytest

from skycell.protocol.config import ConfigError, to_mapping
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


# ------------------------------------------------------------------ derived fields

DERIVED_SETTINGS = [
    # (what a user might write, the field refused, what the message says sets it)
    ("state.width=500", "agent.state.width", "world.area.width"),
    ("state.height=500", "agent.state.height", "world.area.height"),
    ("state.h_min=10", "agent.state.h_min", "world.area.h_min"),
    ("state.h_max=400", "agent.state.h_max", "world.area.h_max"),
    ("state.range_m=300", "agent.state.range_m", "world.comms.range_m"),
    ("state.max_neighbours=3", "agent.state.max_neighbours", "world.comms.max_neighbours"),
    ("agent.state.e_ref=200", "agent.state.e_ref", "world.energy"),
    ("ddqn.episodes=3", "agent.ddqn.episodes", "derived from episodes"),
    ("maddpg.episodes=3", "agent.maddpg.episodes", "derived from episodes"),
    ("maddpg.altitude=150", "agent.maddpg.altitude", "world.uavs.initial_altitude"),
    ("maddpg.max_distance=5", "agent.maddpg.max_distance", "world.uavs.xy_step"),
    ("agent.maddpg={altitude=150, tau=0.1}", "agent.maddpg.altitude", "initial_altitude"),
]


def test_every_derived_field_is_listed_with_what_sets_it():
    # derive() writes exactly the fields DERIVED names: change a source, see which move
    base = sc.load("paper-gmm")
    moved = sc.load(
        "paper-gmm",
        ["area.width=900", "area.height=800", "area.h_min=60", "area.h_max=250",
         "comms.range_m=400", "comms.max_neighbours=4", "energy.mass_kg=8", "energy.k0=70",
         "uavs.initial_altitude=120", "uavs.xy_step=15", "uavs.z_step=8", "episodes=9",
         "method=maddpg"],
    )  # fmt: skip
    a, b = to_mapping(base.agent), to_mapping(moved.agent)
    changed = {f"agent.{sec}.{k}" for sec in a if isinstance(a[sec], dict)
               for k in a[sec] if a[sec][k] != b[sec][k]}  # fmt: skip
    # the world fields derived from the learners (the other world fields were moved by hand)
    wa, wb = {"world": to_mapping(base.world)}, {"world": to_mapping(moved.world)}
    changed |= {d for d in sc.DERIVED if d.startswith("world.")
                if sc._lookup(wa, d.split(".")) != sc._lookup(wb, d.split("."))}  # fmt: skip
    assert changed == set(sc.DERIVED)


@pytest.mark.parametrize(("override", "field", "origin"), DERIVED_SETTINGS)
def test_setting_a_derived_field_is_refused_naming_what_sets_it(override, field, origin):
    with pytest.raises(ConfigError) as e:
        sc.load("paper-gmm", [override])
    msg = str(e.value)
    assert e.value.field == field and origin in msg and "instead" in msg
    assert e.value.source == "--set"


def test_a_file_that_sets_a_derived_field_is_refused_by_name(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text("episodes = 10\n[agent.state]\ne_ref = 200.0\n[agent.ddqn]\nlr = 3e-4\n")
    with pytest.raises(ConfigError) as e:
        sc.load(str(f))
    msg = str(e.value)
    assert "mine.toml" in msg and "agent.state.e_ref = 200.0" in msg
    assert "world.energy" in msg and "world.uavs.z_step" in msg
    # the learner's own fields stay settable from a file
    f.write_text("episodes = 10\n[agent.ddqn]\nlr = 3e-4\n")
    s = sc.load(str(f))
    assert s.agent.ddqn.lr == pytest.approx(3e-4) and s.agent.ddqn.episodes == 10


def test_to_dict_leaves_the_derived_fields_out_and_load_derives_them_again():
    s = sc.load("paper-gmm", ["uavs.count=4", "episodes=7", "energy.model=paper-eq5"])
    d = s.to_dict()
    for dotted in sc.DERIVED:
        node = d
        *parents, last = dotted.split(".")
        for p in parents:
            node = node[p]
        assert last not in node, dotted
    again = sc.load(data=d)
    assert again == s and again.agent.state.e_ref == pytest.approx(598.72, abs=0.01)
    assert again.agent.ddqn.episodes == 7


def _as_older_versions_wrote_it(s: sc.Scenario) -> dict:
    """A scenario mapping with every field, derived ones included (what checkpoints and
    `hub --scenario-json` held before to_dict left them out)."""
    d = to_mapping(s)
    d.pop("source")
    d["swarm"]["transport"] = "zenoh"
    return d


def test_a_mapping_carrying_the_derived_values_it_implies_still_loads():
    s = sc.load("paper-rwp", ["uavs.count=5", "episodes=12"])
    old = _as_older_versions_wrote_it(s)
    assert old["agent"]["state"]["e_ref"] == s.agent.state.e_ref
    assert sc.load(data=old) == s
    # overrides of what derived them apply on top, as they do for a checkpoint's scenario
    shorter = sc.load(data=old, overrides=["episodes=3", "uavs.initial_altitude=150"])
    assert shorter.agent.ddqn.episodes == shorter.agent.maddpg.episodes == 3
    assert shorter.agent.maddpg.altitude == 150.0


@pytest.mark.parametrize(
    ("path", "value"),
    [(("state", "e_ref"), 176.35), (("ddqn", "episodes"), 99), (("maddpg", "altitude"), 50.0)],
)
def test_a_mapping_carrying_a_derived_value_that_differs_is_refused(path, value):
    s = sc.load("paper-gmm")
    old = _as_older_versions_wrote_it(s)
    old["agent"][path[0]][path[1]] = value
    with pytest.raises(ConfigError) as e:
        sc.load(data=old)
    field = f"agent.{path[0]}.{path[1]}"
    expected = to_mapping(s.agent)[path[0]][path[1]]
    assert e.value.field == field and e.value.value == value
    assert f"gives {expected!r}" in str(e.value) and "instead" in str(e.value)


def test_swarm_transport_is_gone_from_files_and_tolerated_in_old_mappings(tmp_path):
    f = tmp_path / "t.toml"
    f.write_text('[swarm]\ntransport = "local"\n')
    with pytest.raises(ConfigError) as e:
        sc.load(str(f))
    assert e.value.field == "swarm.transport" and "unknown key" in str(e.value)
    with pytest.raises(ConfigError):
        sc.load("paper-gmm", ["swarm.transport=local"])
    assert "transport" not in sc.load("paper-gmm").to_dict()["swarm"]
