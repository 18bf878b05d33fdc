"""Grouped MADDPG training (agent/maddpg_group.py) equals the per-agent `MADDPG.update`: the
same weights, targets and Adam state to float rounding, idle agents untouched, checkpoints
that load into a lone learner, and `skycell train` reproducible on both paths."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from skycell.agent.checkpoint import load_checkpoint
from skycell.agent.config import MADDPGConfig
from skycell.agent.maddpg import MADDPG, NETS
from skycell.agent.maddpg_group import MaddpgGroup
from skycell.agent.methods import make_policy
from skycell.tools import scenario as sc
from skycell.tools.learn.train import train
from skycell.tools.swarm.local_swarm import build_policies, run_local

U, D = 4, 19  # 4 agents; maddpg_obs_size(4)


def cfg(**kw) -> MADDPGConfig:
    base = dict(batch_size=16, learning_starts=16, buffer_size=128, actor_hidden=(32, 16),
                critic_hidden=(32, 16))  # fmt: skip
    base.update(kw)
    return MADDPGConfig(**base)


def _transition(rng):
    def f(*shape):
        return rng.random(shape).astype(np.float32)

    return f(U, D), f(U, 3), float(rng.normal()), f(U, D), f(U, 3), bool(rng.random() < 0.1)


def _snapshot(lr: MADDPG) -> list[torch.Tensor]:
    """Every network's weights and (grouped or not) both Adam moments, copied."""
    out = [t.detach().clone() for n in NETS for t in getattr(lr, n).parameters()]
    g = lr.seat.group
    if g is not None:
        for adam in (g.actor_adam, g.critic_adam):
            out += [t.clone() for t in adam.of_agent(lr.seat.slot)]
    else:
        for opt in (lr.actor_opt, lr.critic_opt):
            states = [opt.state[p] for grp in opt.param_groups for p in grp["params"]
                      if p in opt.state]  # fmt: skip
            out += [s["exp_avg"].clone() for s in states] + [
                s["exp_avg_sq"].clone() for s in states
            ]
    return out


def _assert_close(a: MADDPG, b: MADDPG, exact: bool = False) -> None:
    assert a.grad_steps == b.grad_steps
    sa, sb = _snapshot(a), _snapshot(b)
    assert len(sa) == len(sb)
    for x, y in zip(sa, sb, strict=True):
        if exact:
            assert torch.equal(x, y)
        else:
            torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-6)


def _feed(ref, grp, group, steps, idle=None, seed=0) -> int:
    """The same transitions to both; agent idle[0] stores nothing in steps idle[1] (a dead
    UAV): its slot must come out of those flushes bit-identical. Returns the idle checks."""
    rng = np.random.default_rng(seed)
    checked = 0
    for t in range(steps):
        skip = idle is not None and t in idle[1]
        for j in range(U):
            tr = _transition(rng)
            if skip and j == idle[0]:
                continue
            assert ref[j].observe(*tr) == grp[j].observe(*tr)
        before = _snapshot(grp[idle[0]]) if skip else None
        losses = group.flush()
        if before is not None and losses is not None:
            assert np.isnan(losses[idle[0]]).all()
            for x, y in zip(before, _snapshot(grp[idle[0]]), strict=True):
                assert torch.equal(x, y)
            checked += 1
    return checked


def test_grouped_maddpg_equals_the_per_agent_update_with_an_idle_agent():
    c = cfg()
    ref = [MADDPG(D, U, j, c, seed=5) for j in range(U)]
    grp = [MADDPG(D, U, j, c, seed=5) for j in range(U)]
    start = [_snapshot(lr) for lr in grp]
    group = MaddpgGroup(grp)
    assert _feed(ref, grp, group, 40, idle=(2, range(20, 30))) == 10
    assert [lr.grad_steps for lr in grp] == [25, 25, 15, 25]  # learning from step 15 on
    for a, b, s0 in zip(ref, grp, start, strict=True):
        _assert_close(a, b)
        assert a.last_losses == pytest.approx(b.last_losses, rel=1e-4, abs=1e-6)
        assert not torch.equal(s0[0], b.actor[0].weight.detach())  # it did learn
        assert not torch.equal(s0[-1], b.critic_target[-1].bias.detach())
    # the checkpointed optimiser state is the per-agent one, step counts included
    sa, sb = ref[2].learner_state(), grp[2].learner_state()
    for opt in ("actor_opt", "critic_opt"):
        assert sa[opt]["param_groups"] == sb[opt]["param_groups"]
        for k, st in sa[opt]["state"].items():
            assert st["step"] == sb[opt]["state"][k]["step"] == 15
            torch.testing.assert_close(st["exp_avg_sq"], sb[opt]["state"][k]["exp_avg_sq"])


def test_a_grouped_checkpoint_loads_into_a_lone_learner_and_both_go_on_alike(tmp_path):
    c = cfg()
    grp = [MADDPG(D, U, j, c, seed=1) for j in range(U)]
    group = MaddpgGroup(grp)
    _feed([MADDPG(D, U, j, c, seed=1) for j in range(U)], grp, group, 30)
    path = tmp_path / "agent.pt"
    torch.save(grp[3].learner_state(), path)
    st = torch.load(path, weights_only=True)
    for key in NETS:  # the agent's own tensors, not the group's whole storage
        for v in st[key].values():
            assert v.untyped_storage().nbytes() == v.numel() * 4
    solo = MADDPG(D, U, 3, c, seed=77)
    solo.load_learner_state(st)
    solo.replay.load_arrays(grp[3].replay.to_arrays())
    _assert_close(solo, grp[3], exact=True)
    assert torch.equal(solo.actor[0].weight, group.actor.P[0][0][3])  # the slice it acts on
    rng = np.random.default_rng(8)
    for _ in range(6):
        tr = _transition(rng)
        solo.observe(*tr)
        for j in range(U):
            grp[j].observe(*(tr if j == 3 else _transition(rng)))
        group.flush()
    _assert_close(solo, grp[3])
    o = tr[0][3]
    np.testing.assert_allclose(grp[3].act_u(o, False), solo.act_u(o, False), rtol=1e-5)


def test_a_grouped_learner_acts_on_its_updated_weights_and_can_leave():
    c = cfg()
    grp = [MADDPG(D, U, j, c, seed=2) for j in range(U)]
    group = MaddpgGroup(grp)
    ref = MADDPG(D, U, 0, c, seed=2)
    rng = np.random.default_rng(1)
    for _ in range(24):
        tr = _transition(rng)
        for lr in (ref, grp[0]):
            lr.observe(*tr)
        # act_u flushes the queued update first: no explicit flush needed
        np.testing.assert_allclose(grp[0].act_u(tr[3][0], False), ref.act_u(tr[3][0], False),
                                   rtol=1e-5, atol=1e-7)  # fmt: skip
        assert not group.pending
    with pytest.raises(RuntimeError, match="MaddpgGroup"):
        grp[0].update(grp[0].replay.sample(16))
    nets = (grp[0].actor, grp[0].actor_target, grp[0].critic, grp[0].critic_target)
    before = [p.detach().clone() for net in nets for p in net.parameters()]
    group.release()
    # its weights are its own now (a checkpoint of it holds one agent's), and unchanged
    after = [p for net in nets for p in net.parameters()]
    for p, q in zip(after, before, strict=True):
        assert p.untyped_storage().nbytes() == p.numel() * p.element_size()
        assert torch.equal(p, q)
    batch = ref.replay.sample(16)
    grp[0].update(batch)  # its own torch Adam again, with the group's state
    ref.update(batch)
    _assert_close(ref, grp[0])


def test_a_maddpg_group_refuses_learners_that_differ():
    with pytest.raises(ValueError, match="one cfg"):
        MaddpgGroup([MADDPG(D, U, 0, cfg(), 0), MADDPG(D, U, 1, cfg(tau=0.5), 0)])
    with pytest.raises(ValueError, match="one n_agents"):
        MaddpgGroup([MADDPG(D, U, 0, cfg(), 0), MADDPG(D, U + 1, 1, cfg(), 0)])
    ls = [MADDPG(D, U, j, cfg(), 0) for j in range(2)]
    MaddpgGroup(ls)
    with pytest.raises(ValueError, match="already belongs"):
        MaddpgGroup(ls)


TRAIN = ["uavs.count=4", "steps=24", "users.0.count=40", "users.1.count=40", "episodes=2",
         "method=maddpg", "maddpg.batch_size=8", "maddpg.learning_starts=8",
         "maddpg.buffer_size=200", "maddpg.actor_hidden=[32,16]",
         "maddpg.critic_hidden=[32,16]"]  # fmt: skip


def _curves(path):
    with open(path / "curves.csv") as f:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)]


def test_grouped_maddpg_train_is_reproducible_and_is_the_per_agent_training(tmp_path):
    """Same seed, same curves and weights bit-for-bit on the grouped path (the default), and
    the per-agent path (`--per-agent-updates`) ends with the same networks to float rounding."""
    s = sc.load("paper-gmm", TRAIN)
    for name, grouped in (("a", True), ("b", True), ("p", False)):
        train(s, tmp_path / name, progress=False, command="t", grouped=grouped)
    assert _curves(tmp_path / "a") == _curves(tmp_path / "b")
    cks = [load_checkpoint(tmp_path / n / "checkpoint").policies() for n in ("a", "b", "p")]
    for pa, pb, pp in zip(*cks, strict=True):
        assert pa.learner.grad_steps == pp.learner.grad_steps > 30
        _assert_close(pa.learner, pb.learner, exact=True)
        _assert_close(pa.learner, pp.learner)
    ca, cp = _curves(tmp_path / "a"), _curves(tmp_path / "p")
    for a, b in zip(ca, cp, strict=True):
        assert float(a["energy_efficiency_bits_per_joule"]) == pytest.approx(
            float(b["energy_efficiency_bits_per_joule"]), rel=1e-4
        )


def test_two_phase_maddpg_swarm_equals_single_phase_with_a_group():
    """The two phases (every agent stores, one stacked update, every agent acts) change when
    the updates run, not what they compute: the ordinary one-phase loop, where each agent's
    action flushes the queued updates lazily, gives the same run bit-for-bit."""
    s = sc.load("paper-gmm", [*TRAIN, "episodes=1"])
    runs = []
    for two_phase in (True, False):
        pols = build_policies(s, 4, learn=True)
        group = MaddpgGroup.of(pols)
        run = run_local(s, policies=pols, group=group if two_phase else None)
        group.flush()
        assert all(p.learner.grad_steps > 10 for p in pols)
        runs.append((run.hub.counters.episode_summaries[-1], [_snapshot(p.learner) for p in pols]))
    assert runs[0][0] == runs[1][0]
    for a, b in zip(runs[0][1], runs[1][1], strict=True):
        for x, y in zip(a, b, strict=True):
            assert torch.equal(x, y)


def test_a_maddpg_policy_acting_in_two_phases_acts_as_in_one():
    s = sc.load("paper-gmm", [*TRAIN, "episodes=1"])
    a, b = make_policy("maddpg", 1, 4, 7, s.agent), make_policy("maddpg", 1, 4, 7, s.agent)
    a.learning = b.learning = True
    acted = []

    def hook(hub, info):
        obs = hub.observations()[1]
        if obs.done:
            return
        b.prepare(obs, {})
        acted.append((a.act(obs, {}), b.act_prepared(obs)))

    run_local(s, on_step=hook)
    assert len(acted) == 24 and all(x == y for x, y in acted)
    assert a.learner.grad_steps == b.learner.grad_steps > 5
    with pytest.raises(RuntimeError, match="without prepare"):
        a.act_prepared(obs=None)


def test_a_resumed_grouped_maddpg_training_is_the_uninterrupted_one(tmp_path):
    """Stopped after episode 0 and run again: the group is rebuilt from the checkpoint (its
    Adam state and step counts included) and the run ends bit-for-bit where one straight
    run ends."""
    s = sc.load("paper-gmm", TRAIN)
    train(s, tmp_path / "straight", progress=False, command="t")
    train(s, tmp_path / "resumed", progress=False, command="t", stop_after=1)
    train(s, tmp_path / "resumed", progress=False, command="t")
    assert _curves(tmp_path / "straight") == _curves(tmp_path / "resumed")
    a, b = (
        load_checkpoint(tmp_path / n / "checkpoint").policies() for n in ("straight", "resumed")
    )
    for pa, pb in zip(a, b, strict=True):
        assert pa.learner.grad_steps > 30
        _assert_close(pa.learner, pb.learner, exact=True)
