"""Shipped agents (agent/shipped.py, tools/learn/ship.py): how a trained run becomes one, which runs
they fit and which they refuse by name, and that the ones in checkpoints/ are what they say."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from skycell.agent import shipped
from skycell.agent.checkpoint import load_checkpoint
from skycell.tools import scenario as sc
from skycell.tools.learn.ship import ship
from skycell.tools.learn.train import train

TINY = ["uavs.count=3", "steps=25", "users.0.count=40", "users.1.count=40", "episodes=2"]
FAST = ["ddqn.batch_size=32", "ddqn.buffer_size=500", "ddqn.learning_starts=32"]


@pytest.fixture(scope="module")
def shipped_tiny(tmp_path_factory):
    """A tiny CMAD run trained, then shipped into a folder of its own."""
    root = tmp_path_factory.mktemp("ship")
    s = sc.load("paper-gmm", [*TINY, *FAST, "method=cmad"])
    train(s, root / "train", progress=False, command="skycell train --tiny")
    base = root / "checkpoints"
    folder = ship(root / "train", dest=base, runs=4, progress=False)
    return s, base, folder


def test_ship_writes_the_manifest_a_user_needs(shipped_tiny):
    s, base, folder = shipped_tiny
    assert folder == base / "paper-gmm" / "ee" / "cmad"  # paper-gmm learns with reward "ee"
    info = json.loads((folder / shipped.SHIPPED_INFO).read_text())
    assert info["train_command"] == "skycell train --tiny"
    assert info["reward"] == "ee" and info["reward_set"] == "ee"
    refs = info["references_on_the_same_runs"]
    assert set(refs) == {"random", "hover", "spread"}
    assert refs["random"] == info["random_on_the_same_runs"]
    assert {r["seed"] for r in refs.values()} == {info["evaluation"]["seed"]}
    assert info["episodes"] == 2 and info["steps_per_episode"] == 25
    assert info["world_model"] == s.world.model_fingerprint()
    assert info["scenario"]["world"]["uavs"]["count"] == 3
    assert len(info["commit"]) >= 40 or info["commit"] == "unknown"
    ev, rnd = info["evaluation"], info["random_on_the_same_runs"]
    assert ev["runs"] == rnd["runs"] == 4 and ev["seed"] == rnd["seed"]
    key = "energy_efficiency_bits_per_joule"
    assert ev[key]["mean"] > 0 and ev[key]["ci95"] >= 0
    assert ev[key]["mean"] != rnd[key]["mean"]
    # what was shipped flies: the files load, checksums checked, as the trained ones
    ck = load_checkpoint(folder, expect_method="cmad", n_agents=3)
    trained = load_checkpoint(folder.parents[3] / "train")
    for j in range(3):
        a = ck.agents[j]["learner"]["q"]
        b = trained.agents[j]["learner"]["q"]
        assert all((a[k] == b[k]).all() for k in a)


def test_a_run_fits_only_the_same_method_fleet_and_world(shipped_tiny):
    s, base, folder = shipped_tiny
    fp = s.world.model_fingerprint()
    found, why = shipped.find("cmad", s.to_dict(), fp, base=base)
    assert found is not None and found.path == folder and why == ""
    # episode length and seeds do not matter to a trained policy
    longer = sc.load("paper-gmm", [*TINY, *FAST, "method=cmad", "steps=400", "seed=9"])
    assert shipped.find("cmad", longer.to_dict(), fp, base=base)[0] is not None
    # another fleet size, another world model, another method: refused, naming what differs
    bigger = sc.load("paper-gmm", [*TINY, *FAST, "method=cmad", "uavs.count=4"])
    found, why = shipped.find("cmad", bigger.to_dict(), bigger.world.model_fingerprint(), base)
    assert found is None and "world.uavs.count: shipped 3, this run 4" in why
    los = sc.load("paper-gmm", [*TINY, *FAST, "method=cmad", "channel.model=los"])
    found, why = shipped.find("cmad", los.to_dict(), los.world.model_fingerprint(), base)
    assert found is None and "world_model.channel" in why and "'los'" in why
    found, why = shipped.find("mad", s.to_dict(), fp, base=base)
    assert found is None and why == "no shipped mad agents (shipped methods: cmad)"
    # the same world learnt with the paper's reward: another set, refused by name
    paper = sc.load("paper-gmm", [*TINY, *FAST, "method=cmad", "reward=paper"])
    found, why = shipped.find("cmad", paper.to_dict(), fp, base=base)
    assert found is None and "agent.reward: shipped 'ee', this run 'paper'" in why
    # other networks cannot load the shipped weights; other training settings do not matter
    wide = sc.load("paper-gmm", [*TINY, *FAST, "method=cmad", "ddqn.hidden=[64]"])
    found, why = shipped.find("cmad", wide.to_dict(), fp, base=base)
    assert found is None and "agent.ddqn.hidden: shipped [128, 64], this run [64]" in why
    slow = sc.load("paper-gmm", [*TINY, "method=cmad", "ddqn.lr=0.5"])
    assert shipped.find("cmad", slow.to_dict(), fp, base=base)[0] is not None


def test_up_flies_what_fits_and_says_so(shipped_tiny, monkeypatch, capsys):
    from skycell.tools.swarm.up import shipped_checkpoint

    s, base, folder = shipped_tiny
    monkeypatch.setattr(shipped, "root", lambda: base)
    assert shipped_checkpoint(s) == str(folder)
    assert (
        "flying the shipped cmad agents (checkpoints/paper-gmm/ee/cmad" in capsys.readouterr().err
    )
    other = sc.load("paper-gmm", [*TINY, *FAST, "method=cmad", "uavs.count=5"])
    assert shipped_checkpoint(other) is None
    err = capsys.readouterr().err
    assert "do not fit: world.uavs.count: shipped 3, this run 5" in err
    assert "flying untrained cmad networks" in err
    rnd = sc.load("paper-gmm", [*TINY, "method=random"])
    assert shipped_checkpoint(rnd) is None and capsys.readouterr().err == ""


def test_ship_refuses_bad_input_by_name(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "skycell.tools.cli", "ship", str(tmp_path / "nothing")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2 and "no such checkpoint directory" in out.stderr
    assert "Traceback" not in out.stderr
    assert not (Path(shipped.root()) / "paper-gmm" / "nothing").exists()


def test_compare_puts_every_shipped_method_beside_random_on_the_same_runs(
    shipped_tiny, monkeypatch, tmp_path
):
    from skycell.tools.learn.compare import compare, plot, table

    s, base, _ = shipped_tiny
    monkeypatch.setattr(shipped, "root", lambda: base)
    rows = compare(s, runs=3, seed=500, progress=False)
    # mad/maddpg not shipped
    assert [r["method"] for r in rows] == ["cmad", "random", "hover", "spread"]
    assert {r["seed"] for r in rows} == {500} and {r["runs"] for r in rows} == {3}
    text = table(rows)
    ee = {r["method"]: r["energy_efficiency_bits_per_joule"] for r in rows}
    rel = 100 * (ee["random"] / ee["cmad"] - 1)
    line = next(x for x in text.splitlines() if x.startswith("| random |"))
    assert line.endswith(f"| {rel:+.1f} % |")
    plot(rows, tmp_path / "c.png", "t")
    assert (tmp_path / "c.png").stat().st_size > 10_000


SHIPPED_METHODS = ("cmad", "mad", "maddpg")
SHIPPED = [(r, m) for r in shipped.REWARD_SETS for m in SHIPPED_METHODS]


@pytest.mark.parametrize(("reward_set", "method"), SHIPPED)
def test_the_shipped_agents_fit_paper_gmm_and_beat_random(reward_set, method):
    """The checkpoints in checkpoints/paper-gmm/: they load (checksums checked), fit the
    scenario they claim, and on seeded runs they never trained on (the evaluator's seeds
    start a million above the training seed) their EE beats the random policy's with the two
    95 % CIs apart."""
    from skycell.tools.learn.evaluate import evaluate

    rewards = shipped.reward_overrides(reward_set)
    s = sc.load("paper-gmm", [f"method={method}", "steps=300", *rewards])
    found, why = shipped.find(method, s.to_dict(), s.world.model_fingerprint())
    assert found is not None, why
    info = found.info
    assert found.reward_set == reward_set == info["reward_set"]
    assert info["reward"] == shipped.REWARD_SETS[reward_set][method] == found.reward
    assert info["scenario"]["name"] == "paper-gmm" and found.n_agents == 8
    # the commands as a user types them, made at a commit that holds them
    assert info["train_command"].split()[:3] == ["skycell", "train", "--scenario"]
    assert info["ship_command"].split()[:2] == ["skycell", "ship"]
    assert f"--method {method}" in info["train_command"]
    assert "/work" not in info["train_command"] + info["ship_command"]
    assert not info["commit"].endswith("-dirty") and not info["train_commit"].endswith("-dirty")
    train_seed = int(info["scenario"]["seed"])
    policies = load_checkpoint(found.path, expect_method=method, n_agents=8).policies(s.agent)
    seed = train_seed + 2_000_000  # neither a training episode nor ship's evaluation
    ev = evaluate(s, policies, runs=6, seed=seed, progress=False)
    s_rand = sc.load("paper-gmm", ["method=random", "steps=300", *rewards])
    rnd = evaluate(s_rand, None, runs=6, seed=seed, progress=False)
    key = "energy_efficiency_bits_per_joule"
    assert ev[key] - ev[f"{key}_ci95"] > rnd[key] + rnd[f"{key}_ci95"], (ev[key], rnd[key])
    # and what shipped.json says of them is what they do on its own seeds: bit-identical on
    # the CPU that wrote it; on another, numpy's vectorised log and exp round differently
    # (tests/test_golden_run.py) and over 100 x 1500 steps a rare tie (an argmax, a user at
    # the SINR threshold) may flip: an AMD EPYC moved MAD-DDQN's mean EE by 0.06 %, its CI
    # being 4 %. So: the same mean to a tenth of the claimed CI.
    claimed = info["evaluation"]
    s_full = sc.load("paper-gmm", [f"method={method}", f"steps={claimed['steps']}", *rewards])
    again = evaluate(s_full, policies, runs=claimed["runs"], seed=claimed["seed"], progress=False)
    for k in ("energy_efficiency_bits_per_joule", "coverage_pct", "total_energy_j"):
        assert abs(again[k] - claimed[k]["mean"]) <= 0.1 * claimed[k]["ci95"], k


def test_the_wheel_carries_the_shipped_agents(tmp_path):
    """The Docker image installs the package (`pip install .`): the shipped agents must be in
    the wheel, checksums and shipped.json beside them."""
    import shutil
    import zipfile

    root = Path(__file__).resolve().parents[1]
    files = subprocess.run(
        ["git", "-C", str(root), "ls-files", "-co", "--exclude-standard"],
        capture_output=True, text=True, check=True,
    ).stdout.split()  # fmt: skip
    src = tmp_path / "src"  # a copy, so the build leaves nothing in the checkout
    for f in files:
        if (root / f).is_file():
            (src / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(root / f, src / f)
    out = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
         "-w", str(tmp_path), str(src)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    (wheel,) = tmp_path.glob("skycell-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for reward_set, method in SHIPPED:
        base = f"skycell/checkpoints/paper-gmm/{reward_set}/{method}/"
        assert base + "shipped.json" in names and base + "manifest.json" in names
        assert {base + f"agent-{j:03d}.pt" for j in range(8)} <= names


def test_standalone_agents_fly_the_shipped_ones_as_compose_runs_them(tmp_path):
    """`skycell agent` with neither --checkpoint nor --untrained (compose.yaml's agents)
    picks the shipped agents that the hub's Welcome fits, says so in its log, and flies them:
    the Zenoh swarm's summary equals the in-process run of the same seed with the shipped
    checkpoint named outright."""
    from skycell.tools.swarm.up import run_up
    from skycell.tools.swarm.zenoh_swarm import AGENTS_CHOOSE, Swarm

    s = sc.load("paper-gmm", ["method=cmad", "steps=30", "seed=3", "episodes=1"])
    found, why = shipped.find("cmad", s.to_dict(), s.world.model_fingerprint())
    assert found is not None, why
    with Swarm(s, workdir=tmp_path, checkpoint=AGENTS_CHOOSE) as sw:
        sw.start()
        try:
            out = sw.wait(timeout=240)
        except BaseException:
            print(sw.logs())
            raise
        logs = sw.logs()
    assert logs.count("flying the shipped cmad agents (checkpoints/paper-gmm/ee/cmad") == 8
    ref = run_up(s, transport="local", checkpoint=str(found.path), progress=False, log=None)
    for key in ("energy_efficiency_bits_per_joule", "coverage_pct", "total_energy_j",
                "overhead_payload_bits", "steps"):  # fmt: skip
        assert out[key] == ref[key], key


def test_a_shipped_checkpoint_flies_like_the_full_one_but_cannot_learn(shipped_tiny, tmp_path):
    """Shipped agents keep only the acting network (save_checkpoint(flight=True)): they act
    exactly as the full checkpoint does, take a fraction of its bytes, and a run that wants
    to learn from them is refused by name instead of training a critic-less MADDPG or a DDQN
    without its optimiser state."""
    from skycell.agent.checkpoint import CheckpointError
    from skycell.tools.learn.evaluate import evaluate

    s, base, folder = shipped_tiny
    full = load_checkpoint(folder.parents[3] / "train")
    flight = load_checkpoint(folder)
    assert flight.flight and not full.flight
    a = evaluate(s, full.policies(s.agent), runs=2, seed=77, progress=False)
    b = evaluate(s, flight.policies(s.agent), runs=2, seed=77, progress=False)
    assert a["per_run_energy_efficiency"] == b["per_run_energy_efficiency"]
    size = sum(p.stat().st_size for p in folder.glob("agent-*.pt"))
    assert size < 0.5 * sum(p.stat().st_size for p in full.directory.glob("agent-*.pt"))
    with pytest.raises(CheckpointError, match="flight checkpoint.*cannot learn"):
        flight.refuse_learning()
    full.refuse_learning()  # the full one may
    out = subprocess.run(
        [sys.executable, "-m", "skycell.tools.cli", "up", "--transport", "local", "--agents",
         "3", "--steps", "5", "--no-log", "--quiet", "--learn", "--checkpoint", str(folder),
         *[f"--set={x}" for x in TINY]],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 2 and "cannot learn" in out.stderr and "Traceback" not in out.stderr


def test_a_run_that_would_learn_on_with_another_reward_is_refused_by_name(shipped_tiny, tmp_path):
    """The tiny run learnt with reward "ee": `up --learn` from its full checkpoint and a
    resumed `train` with the paper's reward are refused, naming both rewards, and nothing is
    written over; with its own reward `up --learn` goes on."""
    s, base, folder = shipped_tiny
    full = folder.parents[3] / "train"
    common = ["--no-log", "--quiet", *[f"--set={x}" for x in (*TINY, *FAST)]]
    cli = [sys.executable, "-m", "skycell.tools.cli"]
    up = [*cli, "up", "--transport", "local", "--agents", "3", "--steps", "5", "--learn",
          "--checkpoint", str(full), *common]  # fmt: skip
    out = subprocess.run([*up, "--reward", "paper"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "learnt with agent.reward = 'ee', this run sets 'paper'" in out.stderr
    ok = subprocess.run(up, capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr[-2000:]
    before = (full / "progress.json").read_text()
    train = [*cli, "train", "--method", "cmad", "--reward", "paper", "--out", str(full),
             "--quiet", *[f"--set={x}" for x in (*TINY, *FAST, "episodes=3")]]  # fmt: skip
    out = subprocess.run(train, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "agent.reward = 'ee'" in out.stderr
    assert "Traceback" not in out.stderr
    assert (full / "progress.json").read_text() == before


def _claimed(reward_set: str, method: str) -> dict:
    return json.loads(
        (shipped.root() / "paper-gmm" / reward_set / method / "shipped.json").read_text()
    )


def test_the_shipped_ee_agents_raise_ee_above_hovering_and_the_paper_ones_do_not():
    """What README's "Shipped agents" says of the shipped sets, from their shipped.json (whose
    numbers test_the_shipped_agents_fit_paper_gmm_and_beat_random reproduces): on the same 100
    runs of 1500 steps, the ee CMAD-DDQN agents' EE is above hovering's with the CIs apart, at
    hovering's energy within 5 %, losing at most a tenth of the UAVs the paper-reward agents
    lose to their batteries (0.01 against 0.46 a run), and above the ee MAD-DDQN's, itself
    above MADDPG's; the agents that learnt the paper's Eq. 9-10 stay below hovering."""
    key = "energy_efficiency_bits_per_joule"

    def low(ev):
        return ev[key]["mean"] - ev[key]["ci95"]

    def high(ev):
        return ev[key]["mean"] + ev[key]["ci95"]

    cmad, mad, maddpg = (_claimed("ee", m) for m in SHIPPED_METHODS)
    seeds = {c["evaluation"]["seed"] for c in (cmad, mad, maddpg)}
    assert len(seeds) == 1  # the same runs for every method and reference
    hover = cmad["references_on_the_same_runs"]["hover"]
    ev = cmad["evaluation"]
    assert low(ev) > high(hover)
    assert ev["total_energy_j"]["mean"] < 1.05 * hover["total_energy_j"]["mean"]
    assert ev["deaths"]["mean"] <= 0.1 * _claimed("paper", "cmad")["evaluation"]["deaths"]["mean"]
    assert low(ev) > high(mad["evaluation"]) and low(mad["evaluation"]) > high(maddpg["evaluation"])
    for method in ("cmad", "mad"):
        paper = _claimed("paper", method)
        assert high(paper["evaluation"]) < low(paper["references_on_the_same_runs"]["hover"])


@pytest.mark.parametrize("reward_set", list(shipped.REWARD_SETS))
def test_reward_flag_picks_the_shipped_set_and_the_run_names_it(reward_set):
    """`skycell up --reward SET` (and compose's SKYCELL_REWARD, which passes it) flies that
    set's agents, says which on stderr, and names the reward in its summary; without the flag
    the scenario's reward (ee for paper-gmm) picks."""
    flag = [] if reward_set == "ee" else ["--reward", reward_set]
    out = subprocess.run(
        [sys.executable, "-m", "skycell.tools.cli", "up", "--transport", "local", "--steps",
         "3", "--no-log", "--quiet", *flag],
        capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    reward = shipped.REWARD_SETS[reward_set]["cmad"]
    assert (
        f"flying the shipped cmad agents (checkpoints/paper-gmm/{reward_set}/cmad: "
        f"reward {reward!r}" in out.stderr
    )
    assert f"8 agents, cmad, reward {reward!r}" in out.stdout
    # a standalone agent (compose's) picks with its own --reward among the sets that fit the
    # hub's world (MADDPG's coverage range follows its reward, so compose gives hub and agents
    # the same SKYCELL_REWARD)
    hub = sc.load("paper-gmm", ["method=cmad", *shipped.reward_overrides("ee")])
    picked = shipped.with_reward("cmad", hub.to_dict(), reward)
    found, why = shipped.find("cmad", picked, hub.world.model_fingerprint())
    assert found is not None and found.reward_set == reward_set, why
    s = sc.load("paper-gmm", ["method=maddpg", *shipped.reward_overrides(reward_set)])
    found, why = shipped.find("maddpg", s.to_dict(), s.world.model_fingerprint())
    assert found is not None and found.reward_set == reward_set, why


def test_compare_writes_the_summary_json_it_accepts(tmp_path):
    """Every flag compare accepts does what it says: --summary-json writes its rows."""
    path = tmp_path / "c.json"
    out = subprocess.run(
        [sys.executable, "-m", "skycell.tools.cli", "compare", "--runs", "2", "--steps", "20",
         "--quiet", "--reward", "paper", "--summary-json", str(path)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    got = json.loads(path.read_text())
    assert got["reward"] == "paper" and "reward 'paper'" in out.stdout
    methods = [r["method"] for r in got["rows"]]
    assert methods == ["cmad", "mad", "maddpg", "random", "hover", "spread"]
    assert {r["runs"] for r in got["rows"]} == {2}
