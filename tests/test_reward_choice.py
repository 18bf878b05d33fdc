"""The DDQN reward as a choice (agent.reward, docs/MODEL.md, State and reward): the EE-aligned
reward's arithmetic, that its return ranks scripted behaviours as their measured energy
efficiency does (and what the paper's Eq. 9-10 makes of the same behaviours), and that a
learner goes on only with the reward it learnt."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_agent_reward import obs as _obs
from test_agent_reward import tel

from skycell.agent.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from skycell.agent.methods import HOVER, CmadPolicy, MadPolicy, make_policy
from skycell.agent.reward import Snapshot, ee_reward, ee_scale
from skycell.protocol.config import ConfigError
from skycell.protocol.messages import Action
from skycell.tools import scenario as sc
from skycell.tools.swarm.local_swarm import run_local


def test_ee_reward_is_the_neighbourhoods_users_per_joule_scaled_by_hover():
    cfg = sc.load("paper-gmm", ["reward=ee"]).agent
    assert cfg.state.e_hover == pytest.approx(168.48, abs=0.01)  # derived: dt P(0), zeng2019
    pol = CmadPolicy(0, 8, 0, cfg)
    pol.act(_obs(step=0, energy=168.48), {})
    # own 60 users at hover power, neighbour 1: 40 users climbing (1738.08 J); neighbour 2's
    # telemetry is for another step, so it is not a member
    inbox = {1: tel(1, score=40, energy=1738.08), 2: tel(2, step=0, score=99, energy=1.0)}
    pol.act(_obs(score=60, energy=168.48, neighbours=(1, 2)), inbox)
    e_hover = cfg.state.e_hover
    want = (60 + 40) / (e_hover + 1738.08) * e_hover * 8 / 400
    assert pol.last_reward.total == pytest.approx(want, rel=1e-12)
    # every member serving its fair share (400 / 8) at hover power scores exactly 1
    assert ee_reward(Snapshot(50, e_hover, 100, 2 * e_hover), ee_scale(e_hover, 8, 400)).total \
        == pytest.approx(1.0)  # fmt: skip


def test_ee_reward_does_not_pay_for_a_crowd():
    """Adding members that serve and spend as the agent does leaves the reward where it was
    (the ratio of two sums), so moving next to others earns nothing by itself."""
    scale = ee_scale(168.48, 8, 400)
    alone = ee_reward(Snapshot(30, 168.48, 30, 168.48), scale).total
    crowd = ee_reward(Snapshot(30, 168.48, 180, 6 * 168.48), scale).total
    assert crowd == pytest.approx(alone)


def test_mad_ee_reward_uses_the_hubs_score_and_only_its_own_energy():
    cfg = sc.load("paper-gmm", ["reward=ee"]).agent
    pol = MadPolicy(0, 8, 0, cfg)
    pol.act(_obs(step=0), {})
    pol.act(_obs(score=20, energy=125.78, neighbours=(3, 5), neighbourhood_score=90), {})
    want = 90 / (3 * 125.78) * cfg.state.e_hover * 8 / 400
    assert pol.last_reward.total == pytest.approx(want, rel=1e-12)


def test_paper_reward_is_still_eq_9_10():
    cfg = sc.load("paper-gmm", ["reward=paper"]).agent
    pol = CmadPolicy(0, 8, 0, cfg)
    pol.act(_obs(step=0, score=10, energy=168.48), {})
    pol.act(_obs(score=12, energy=125.78), {})
    r = pol.last_reward
    assert (r.u, r.s) == (1.0, 1.0)  # C_o 10 -> 12 rose, own score rose
    assert r.w == pytest.approx((168.48 - 125.78) / (168.48 + 125.78))


# ------------------------------------------------------------ scripted behaviours

BEHAVIOURS = ("grid", "hover", "shuttle", "bob", "random")


class _Scripted(CmadPolicy):
    """A CMAD-DDQN agent whose moves are scripted: it scores every transition with the
    run's reward as a learning agent would, and keeps the rewards it scored."""

    def __init__(self, j, n, seed, cfg, kind):
        super().__init__(j, n, seed, cfg)
        self.kind, self.history, self.rng = kind, [], np.random.default_rng(seed)
        self.learning = False

    def _close(self, obs, inbox):
        before = self.last_reward
        state = super()._close(obs, inbox)
        if self.last_reward is not before:
            self.history.append(float(self.last_reward.total))
        return state

    def act_prepared(self, obs):
        self._state = None
        act = {"agent": obs.agent, "episode": obs.episode, "step": obs.step}
        if not obs.alive or self.kind == "hover":
            return Action(**act, index=HOVER)
        if self.kind == "shuttle":  # sideways, 20 m each way
            return Action(**act, index=obs.step % 2)
        if self.kind == "bob":  # up and down 10 m
            return Action(**act, index=4 + obs.step % 2)
        if self.kind == "random":
            return Action(**act, index=int(self.rng.integers(0, 7)))
        # grid: fly to a 4 x 2 grid at the altitude it starts at, then hover there
        row, col = divmod(self.agent_id, 4)
        dx = (col + 0.5) * 250.0 - obs.pos[0]
        dy = (row + 0.5) * 500.0 - obs.pos[1]
        d = math.hypot(dx, dy)
        if d < 1e-6:
            return Action(**act, index=HOVER)
        s = min(20.0, d) / d
        return Action(**act, move=(dx * s, dy * s, 0.0))


def _score(kind: str, reward: str, seed: int = 3) -> tuple[float, float]:
    """(mean per-step reward over agents, measured EE) of one 300-step episode."""
    s = sc.load("paper-gmm", [f"reward={reward}", "steps=300", "episodes=1", f"seed={seed}"])
    pols = [_Scripted(j, 8, seed * 100 + j, s.agent, kind) for j in range(8)]
    run = run_local(s, policies=pols)
    ee = run.hub.counters.episode_summaries[-1]["energy_efficiency_bits_per_joule"]
    return float(np.mean([np.mean(p.history) for p in pols])), float(ee)


@pytest.fixture(scope="module")
def scored() -> dict[str, dict[str, tuple[float, float]]]:
    return {r: {k: _score(k, r) for k in BEHAVIOURS} for r in ("ee", "paper")}


@pytest.mark.slow
def test_ee_reward_ranks_behaviours_as_their_energy_efficiency(scored):
    by_ee = sorted(BEHAVIOURS, key=lambda k: -scored["ee"][k][1])
    by_reward = sorted(BEHAVIOURS, key=lambda k: -scored["ee"][k][0])
    assert by_ee[0] == "grid" and by_ee[-1] == "bob"  # the world itself: placement, climbs
    assert by_reward == by_ee


@pytest.mark.slow
def test_paper_reward_ranks_them_otherwise(scored):
    """Recorded as it is: Eq. 9-10 pays for change, so shuttling sideways (the neighbourhood's
    count moves every step) beats hovering at a good placement, the behaviour with the best
    EE, and hovering where they start comes last."""
    paper = {k: scored["paper"][k][0] for k in BEHAVIOURS}
    ee = {k: scored["paper"][k][1] for k in BEHAVIOURS}
    assert ee == {k: scored["ee"][k][1] for k in BEHAVIOURS}  # the reward changes no move
    assert paper["shuttle"] > paper["random"] > paper["bob"] > paper["grid"] > paper["hover"]
    assert ee["grid"] > ee["shuttle"] and paper["grid"] < paper["shuttle"]


# ------------------------------------------------------------ choosing, and keeping, a reward


def test_unknown_reward_is_refused_naming_the_field_and_the_choices():
    with pytest.raises(ConfigError) as exc:
        sc.load("paper-gmm", ["reward=fast"])
    text = str(exc.value)
    assert "agent.reward" in text and "'ee'" in text and "'paper'" in text and "fast" in text


def test_e_hover_is_derived_and_cannot_be_set():
    with pytest.raises(ConfigError) as exc:
        sc.load("paper-gmm", ["state.e_hover=100"])
    assert "agent.state.e_hover" in str(exc.value) and "world.energy" in str(exc.value)


def test_a_checkpoint_learns_on_only_with_its_own_reward(tmp_path):
    s = sc.load("paper-gmm", ["reward=ee", "uavs.count=2"])
    pols = [make_policy("cmad", j, 2, j, s.agent) for j in range(2)]
    save_checkpoint(tmp_path, pols, s.to_dict(), "test", s.world.model_fingerprint())
    ck = load_checkpoint(tmp_path)
    assert ck.reward == "ee"
    ck.refuse_other_reward(s.agent)  # the same reward: goes on
    other = sc.load("paper-gmm", ["reward=paper", "uavs.count=2"])
    with pytest.raises(CheckpointError) as exc:
        ck.refuse_other_reward(other.agent)
    assert "agent.reward = 'ee'" in str(exc.value) and "'paper'" in str(exc.value)


def test_a_cmad_checkpoint_flies_in_its_own_state_form_and_learns_on_only_in_it(tmp_path):
    # the paper's distance form, saved; the default became the bearing form (agent/state.py)
    s = sc.load("paper-gmm", ["uavs.count=2", "state.neighbours=distance"])
    assert sc.load("paper-gmm").agent.state.neighbours == "bearing"
    pols = [make_policy("cmad", j, 2, j, s.agent) for j in range(2)]
    assert pols[0].state_size == 23
    save_checkpoint(tmp_path, pols, s.to_dict(), "test", s.world.model_fingerprint())
    ck = load_checkpoint(tmp_path)
    assert ck.neighbours == "distance" and ck.config().state.neighbours == "distance"
    default = sc.load("paper-gmm", ["uavs.count=2"])
    flown = ck.policy(0, default.agent)  # flying: built in the checkpoint's own form
    assert flown.state_size == 23 and flown.cfg.state.neighbours == "distance"
    ck.refuse_other_reward(s.agent)  # its own form: goes on
    with pytest.raises(CheckpointError) as exc:
        ck.refuse_other_reward(default.agent)
    text = str(exc.value)
    assert "agent.state.neighbours = 'distance'" in text and "'bearing'" in text
    # a checkpoint saved before the choice (no `neighbours` in its hyperparameters) is the
    # paper's form
    for st in ck.agents.values():
        st["hyperparameters"]["state"].pop("neighbours")
    assert ck.neighbours == "distance" and ck.policy(1, default.agent).state_size == 23
    with pytest.raises(ConfigError) as bad:
        sc.load("paper-gmm", ["state.neighbours=angles"])
    assert "agent.state.neighbours" in str(bad.value) and "'bearing'" in str(bad.value)
