"""CMAD-DDQN learns: a short seeded training run beats the random policy on total EE.

About a minute of CPU: 100 episodes of 50 steps, 4 UAVs, 200 users, minibatch 64 (every
other hyperparameter as in the paper's Table 3 but the learning rate, 1e-3, for a run this
short). Evaluation: 400 seeded runs of each method, greedy, in one vectorised batch. The test
asserts that the confidence intervals do not overlap and records both figures.
"""

from __future__ import annotations

import json

import pytest

from skycell.agent.checkpoint import load_checkpoint
from skycell.tools import scenario as sc
from skycell.tools.learn.evaluate import evaluate
from skycell.tools.learn.train import train

SCENARIO = [
    "uavs.count=4",
    "steps=50",
    "users.0.count=100",
    "users.1.count=100",
    "ddqn.batch_size=64",
    "ddqn.buffer_size=5000",
    "ddqn.learning_starts=64",
    "ddqn.lr=1e-3",
    "seed=1",
]


@pytest.mark.slow
def test_trained_cmad_beats_random_on_total_ee(tmp_path, record_property):
    s = sc.load("paper-gmm", [*SCENARIO, "episodes=100", "method=cmad"])
    train(s, tmp_path / "cmad", progress=False, command="tests/test_learning.py")
    policies = load_checkpoint(tmp_path / "cmad" / "checkpoint").policies(s.agent)
    cmad = evaluate(s, policies, runs=400, progress=False)
    rnd = evaluate(sc.load("paper-gmm", [*SCENARIO, "method=random"]), runs=400, progress=False)
    figures = {
        m["method"]: (
            m["energy_efficiency_bits_per_joule"],
            m["energy_efficiency_bits_per_joule_ci95"],
        )
        for m in (cmad, rnd)
    }
    record_property("ee_mean_ci95", json.dumps(figures))
    print("total EE, mean and 95% CI half-width:", figures)
    (c_mean, c_ci), (r_mean, r_ci) = figures["cmad"], figures["random"]
    assert c_mean - c_ci > r_mean + r_ci, figures
