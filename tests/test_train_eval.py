"""Training through the in-process swarm, and the vectorised evaluator held against it."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from skycell.agent.checkpoint import CheckpointError, load_checkpoint
from skycell.tools import scenario as sc
from skycell.tools.cli import main
from skycell.tools.learn.evaluate import evaluate
from skycell.tools.learn.simulate import simulate
from skycell.tools.learn.train import train
from skycell.tools.swarm.local_swarm import build_policies, run_local

SMALL = ["uavs.count=5", "steps=30", "users.0.count=60", "users.1.count=60", "episodes=1"]
FAST_DDQN = ["ddqn.batch_size=32", "ddqn.buffer_size=2000", "ddqn.learning_starts=32"]
FAST_MADDPG = ["maddpg.batch_size=32", "maddpg.buffer_size=2000", "maddpg.learning_starts=32"]


@pytest.mark.parametrize("method", ["cmad", "mad", "maddpg", "random", "hover", "spread"])
def test_one_batched_eval_run_is_the_swarm_run_with_that_seed(method):
    """Same seed, same (untrained) agents: the evaluator's run equals the in-process swarm's,
    metrics and control overhead to the bit. MADDPG's continuous actions come from a batched
    matmul whose summation order differs from the agent's own (agent/batched.py), so its
    moves agree to float32 rounding, not always to the bit."""
    s = sc.load("paper-gmm", [*SMALL, f"method={method}", "seed=21"])
    run = run_local(s)
    swarm = run.hub.counters.episode_summaries[-1]
    ev = evaluate(s, build_policies(s, 5, learn=False), runs=1, seed=21, progress=False)
    for key in (
        "energy_efficiency_bits_per_joule",
        "coverage_pct",
        "total_energy_j",
        "fairness_users",
        "fairness_load",
    ):
        if method == "maddpg":
            assert ev[key] == pytest.approx(swarm[key], rel=1e-6), key
        else:
            assert ev[key] == swarm[key], key
    tot = run.ledger.totals()
    assert ev["overhead_payload_bits"] == tot["payload_bits"]
    assert ev["overhead_wire_bits"] == tot["wire_bits"]
    if method in ("cmad", "maddpg"):
        assert tot["payload_bits"] > 0
    else:
        assert tot["payload_bits"] == 0


def test_a_batch_equals_its_runs_evaluated_one_by_one():
    s = sc.load("paper-gmm", [*SMALL, "method=cmad"])
    pols = build_policies(s, 5, learn=False)
    batch = evaluate(s, pols, runs=3, seed=100, progress=False)
    singles = [evaluate(s, pols, runs=1, seed=100 + r, progress=False) for r in range(3)]
    assert batch["per_run_energy_efficiency"] == [
        x["per_run_energy_efficiency"][0] for x in singles
    ]
    mean = np.mean(batch["per_run_energy_efficiency"])
    assert batch["energy_efficiency_bits_per_joule"] == pytest.approx(mean)
    assert batch["energy_efficiency_bits_per_joule_ci95"] > 0


def test_simulate_random_runs_are_the_random_swarm_runs():
    s = sc.load("paper-gmm", [*SMALL, "method=random", "seed=4"])
    out = simulate(s, runs=2, policy="random", progress=False)
    per_seed = []
    for seed in (4, 5):
        run = run_local(sc.load("paper-gmm", [*SMALL, "method=random", f"seed={seed}"]))
        per_seed.append(run.hub.counters.episode_summaries[-1]["energy_efficiency_bits_per_joule"])
    assert out["energy_efficiency_bits_per_joule"] == pytest.approx(np.mean(per_seed), rel=1e-12)


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_train_writes_curves_and_checkpoints_and_resumes_exactly(tmp_path):
    s3 = sc.load("paper-gmm", [*SMALL, *FAST_DDQN, "episodes=3", "method=cmad", "steps=20"])
    straight = tmp_path / "straight"
    train(s3, straight, progress=False, command="test")
    rows = _rows(straight / "curves.csv")
    assert [int(float(r["episode"])) for r in rows] == [0, 1, 2]
    for key in (
        "energy_efficiency_bits_per_joule",
        "fairness_users",
        "connected_users_mean",
        "reward_0",
        "energy_4",
        "users_2",
        "epsilon",
    ):
        assert key in rows[0], key
    eps = [float(r["epsilon"]) for r in rows]
    assert eps[0] > eps[1] > eps[2]  # the linear schedule advanced per episode
    assert (straight / "curves.png").stat().st_size > 10_000
    ck = load_checkpoint(straight / "checkpoint")
    assert ck.method == "cmad" and len(ck.policies()) == 5 and ck.command == "test"

    # the same training, stopped after 2 episodes and resumed: identical curves and weights
    resumed = tmp_path / "resumed"
    train(s3, resumed, progress=False, command="test", stop_after=2)
    assert len(_rows(resumed / "curves.csv")) == 2
    train(s3, resumed, progress=False, command="test")
    again = _rows(resumed / "curves.csv")
    for a, b in zip(rows, again, strict=True):
        for key in ("energy_efficiency_bits_per_joule", "reward_mean", "total_energy_j"):
            assert a[key] == b[key], key
    w1 = load_checkpoint(straight / "checkpoint").policies()[0].learner.q.state_dict()
    w2 = load_checkpoint(resumed / "checkpoint").policies()[0].learner.q.state_dict()
    for k in w1:
        assert np.array_equal(w1[k].numpy(), w2[k].numpy()), k


def test_train_then_eval_and_up_from_the_checkpoint_via_the_cli(tmp_path, capsys):
    out = tmp_path / "run"
    args = [
        "--scenario",
        "paper-gmm",
        "--set",
        "uavs.count=5",
        "--set",
        "users.0.count=60",
        "--set",
        "users.1.count=60",
        "--steps",
        "20",
        "--quiet",
    ]
    sets = [a for x in FAST_MADDPG for a in ("--set", x)]
    assert (
        main(["train", "--method", "maddpg", "--episodes", "1", "--out", str(out), *args, *sets])
        == 0
    )
    summary = tmp_path / "eval.json"
    assert (
        main(
            [
                "eval",
                "--checkpoint",
                str(out / "checkpoint"),
                "--runs",
                "4",
                "--steps",
                "20",
                "--quiet",
                "--summary-json",
                str(summary),
            ]
        )
        == 0
    )
    got = json.loads(summary.read_text())
    assert got["method"] == "maddpg" and got["runs"] == 4 and got["agents"] == 5
    assert got["overhead_bits_per_uav_step"] > 0  # MADDPG talks to everyone
    for key in (
        "energy_efficiency_bits_per_joule",
        "coverage_pct",
        "total_energy_j",
        "fairness_users",
        "fairness_load",
    ):
        assert f"{key}_ci95" in got
    up_json = tmp_path / "up.json"
    assert (
        main(
            [
                "up",
                "--transport",
                "local",
                "--method",
                "maddpg",
                "--agents",
                "5",
                "--checkpoint",
                str(out / "checkpoint"),
                "--no-learn",
                *args,
                "--no-log",
                "--summary-json",
                str(up_json),
            ]
        )
        == 0
    )
    assert json.loads(up_json.read_text())["method"] == "maddpg"


def test_a_mismatched_checkpoint_is_refused_naming_what_differs(tmp_path, capsys):
    out = tmp_path / "run"
    s = sc.load("paper-gmm", [*SMALL, *FAST_DDQN, "method=mad", "steps=10"])
    train(s, out, progress=False)
    with pytest.raises(CheckpointError, match="method"):
        load_checkpoint(out / "checkpoint", expect_method="cmad")
    with pytest.raises(CheckpointError, match="agents"):
        load_checkpoint(out / "checkpoint", n_agents=8)
    code = main(
        [
            "up",
            "--transport",
            "local",
            "--method",
            "cmad",
            "--agents",
            "5",
            "--checkpoint",
            str(out / "checkpoint"),
            "--steps",
            "5",
            "--quiet",
            "--no-log",
        ]
    )
    assert code == 2
    assert "method" in capsys.readouterr().err


def test_a_checkpoint_of_another_world_model_is_refused_by_name(tmp_path, capsys):
    """A checkpoint records the world model it was trained on; running it in another is
    refused, naming each difference, unless --allow-model-mismatch."""
    out = tmp_path / "run"
    s = sc.load("paper-gmm", [*SMALL, *FAST_DDQN, "method=mad", "steps=10"])
    train(s, out, progress=False)
    ck = load_checkpoint(out)  # the folder train --out wrote stands for its checkpoint/
    assert ck.directory == out / "checkpoint"
    assert ck.world_model == s.world.model_fingerprint()
    assert ck.world_model["channel"]["model"] == "a2g"
    printed = sc.load("paper-as-printed", [*SMALL, "method=mad"])
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(out, world_model=printed.world.model_fingerprint())
    msg = str(e.value)
    assert "channel.model: checkpoint 'a2g', this run 'los'" in msg
    assert "energy: checkpoint 'zeng2019', this run 'paper-eq5'" in msg
    assert "--allow-model-mismatch" in msg
    base = ["--method", "mad", "--checkpoint", str(out), "--steps", "5", "--quiet"]
    small = [a for x in SMALL for a in ("--set", x)]
    for cmd in (
        ["eval", "--scenario", "paper-as-printed", "--runs", "2", *small, *base[2:]],
        ["up", "--transport", "local", "--agents", "5", "--scenario", "paper-as-printed"]
        + [*small, *base, "--no-log"],
    ):
        capsys.readouterr()
        assert main(cmd) == 2, cmd
        err = capsys.readouterr().err
        assert "another world model" in err and "channel.model" in err
        assert main([*cmd, "--allow-model-mismatch"]) == 0, cmd
        assert "running it anyway" in capsys.readouterr().err


def test_a_checkpoint_without_a_world_model_is_world_v1(tmp_path, capsys):
    out = tmp_path / "run"
    s = sc.load("paper-gmm", [*SMALL, *FAST_DDQN, "method=mad", "steps=10"])
    train(s, out, progress=False)
    for f in (out / "checkpoint").glob("agent-*.pt"):
        st = torch.load(f, weights_only=True)
        del st["world_model"]  # as world v1 wrote them
        torch.save(st, f)
    (out / "checkpoint" / "manifest.json").unlink()  # nor had they checksums
    with pytest.raises(CheckpointError, match="world_model: checkpoint 1, this run 2"):
        load_checkpoint(out, world_model=s.world.model_fingerprint(), allow_unverified=True)
    cmd = ["eval", "--checkpoint", str(out), "--runs", "2", "--quiet"]
    assert main(cmd) == 2
    assert "--allow-unverified" in capsys.readouterr().err
    assert main([*cmd, "--allow-unverified"]) == 2
    assert "world_model: checkpoint 1" in capsys.readouterr().err


def test_zenoh_agents_refuse_or_allow_a_world_model_mismatch(tmp_path):
    """Over Zenoh (one OS process per agent) the same refusal happens before anything
    starts, and --allow-model-mismatch reaches the agent processes."""
    import subprocess
    import sys

    out = tmp_path / "run"
    s = sc.load("paper-gmm", [*SMALL, *FAST_DDQN, "method=mad", "steps=10"])
    train(s, out, progress=False)
    cmd = [sys.executable, "-m", "skycell.tools.cli", "up", "--agents", "5", "--method", "mad"]
    cmd += ["--checkpoint", str(out), "--scenario", "paper-as-printed", "--steps", "6"]
    cmd += [a for x in SMALL[2:4] for a in ("--set", x)] + ["--no-log", "--quiet"]
    refused = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert refused.returncode == 2 and "channel.model" in refused.stderr
    assert "checkpoint 'urban', this run (none)" in refused.stderr
    js = tmp_path / "up.json"
    ok = subprocess.run(
        [*cmd, "--allow-model-mismatch", "--summary-json", str(js)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert json.loads(js.read_text())["steps"] > 0
