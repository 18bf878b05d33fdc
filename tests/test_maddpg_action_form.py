"""MADDPG's actor in Cartesian form (agent/maddpg.py, docs/MODEL.md MADDPG): the move it flies,
the features its critic sees and the gradient at the hover point agree, and a checkpoint of
the old polar form is refused by name."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from skycell.agent.maddpg import (
    ACTION_FORM,
    MADDPG,
    ActionFormError,
    encode_action,
    encode_u,
    u_to_heading_distance,
)
from skycell.agent.policy import MOVE_SLACK
from skycell.agent.shipped import root as shipped_root
from skycell.protocol.config import ConfigError
from skycell.tools import scenario as sc


def test_the_move_flown_and_the_critic_features_are_the_same_action():
    rng = np.random.default_rng(0)
    us = np.concatenate([rng.uniform(-1, 1, (500, 2)), [[0, 0], [1, 1], [-1, 0], [0, -1e-9]]])
    for u in us:
        h, d = u_to_heading_distance(u, 20.0)
        assert 0.0 <= h < 2 * np.pi and 0.0 <= d <= 20.0 * (1 - MOVE_SLACK)
        # the move is 20 u, pulled onto the disc of radius 20 when u lies outside the unit disc
        want = 20.0 * u / max(1.0, float(np.hypot(*u)))
        np.testing.assert_allclose([d * np.cos(h), d * np.sin(h)], want, atol=1e-4)
        got = encode_u(torch.tensor(u[None], dtype=torch.float64))[0].numpy()
        np.testing.assert_allclose(got, encode_action(h, d, 20.0), atol=1e-5)


def test_at_the_hover_point_the_actor_still_learns_where_to_go():
    """The polar form's heading gradient is proportional to the distance, so at distance 0 an
    actor cannot learn a direction; in Cartesian form the gradient of a critic that prefers
    moving north-east points north-east from the hover point itself."""
    u = torch.zeros(1, 2, dtype=torch.float64, requires_grad=True)
    w = torch.tensor([0.3, 0.7, 0.1], dtype=torch.float64)  # Q rises with dx, dy and distance
    (encode_u(u) @ w).sum().backward()
    g = u.grad[0].numpy()
    assert np.all(np.isfinite(g)) and g[0] == pytest.approx(0.3) and g[1] == pytest.approx(0.7)


def test_a_polar_form_checkpoint_is_refused_by_name():
    cfg = sc.load("paper-gmm", ["method=maddpg"]).agent.maddpg
    a = MADDPG(19, 4, 0, cfg, seed=1)
    st = a.learner_state()
    assert st["action_form"] == ACTION_FORM == "cartesian"
    MADDPG(19, 4, 0, cfg, seed=2).load_learner_state(st)  # its own form loads
    for state in ({k: v for k, v in st.items() if k != "action_form"}, a.flight_state()):
        state.pop("action_form", None)  # a state saved before the choice: the polar form
        with pytest.raises(ActionFormError, match="action_form 'polar'.*flies 'cartesian'"):
            MADDPG(19, 4, 0, cfg, seed=2).load_learner_state(state)
        polar = dataclasses.replace(cfg, action_form="polar")
        MADDPG(19, 4, 0, polar, seed=2).load_learner_state(state)  # in its own form it loads


def test_a_checkpoint_flies_in_the_form_it_was_trained_in(tmp_path):
    """The shipped `paper` MADDPG agents were trained in the polar form: they fly in it, in a
    run whose configuration names the default form, and the same actor outputs give the moves
    of the polar mapping."""
    from skycell.agent.checkpoint import load_checkpoint

    s = sc.load("paper-gmm", ["method=maddpg", "maddpg.reward=interference-free"])
    ck = load_checkpoint(
        shipped_root() / "paper-gmm" / "paper" / "maddpg",
        expect_method="maddpg",
        n_agents=8,
        world_model=s.world.model_fingerprint(),
    )
    assert s.agent.maddpg.action_form == "cartesian"
    pols = ck.policies(s.agent)
    assert {p.cfg.maddpg.action_form for p in pols} == {"polar"}
    u = np.array([0.5, -0.5])
    assert u_to_heading_distance(u, 20.0, "polar") == pytest.approx((1.5 * np.pi, 5.0))
    with pytest.raises(ConfigError, match=r"action_form = 'spiral'.*cartesian, polar"):
        sc.load("paper-gmm", ["method=maddpg", "maddpg.action_form=spiral"])
