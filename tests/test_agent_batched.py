"""Stacked networks: batched inference, and the grouped DDQN training (agent/grouped.py), equal
the per-agent path."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from skycell.agent.batched import BatchedActor, BatchedGreedy
from skycell.agent.checkpoint import load_checkpoint
from skycell.agent.config import AgentConfig, DDQNConfig
from skycell.agent.ddqn import DDQN
from skycell.agent.grouped import DdqnGroup
from skycell.agent.maddpg import u_to_heading_distance
from skycell.agent.methods import make_policy
from skycell.protocol.config import ConfigError
from skycell.tools import scenario as sc
from skycell.tools.learn.train import train
from skycell.tools.swarm.local_swarm import build_policies, run_local

U = 4


def cfg(**kw) -> DDQNConfig:
    base = dict(hidden=(32, 16), batch_size=16, learning_starts=16, buffer_size=128,
                target_period=3)  # fmt: skip
    base.update(kw)
    return DDQNConfig(**base)


def learners(c=None) -> list[DDQN]:
    c = c or cfg()
    out = []
    rng = np.random.default_rng(0)
    for j in range(U):
        lr = DDQN(23, 7, c, seed=9, agent_id=j)
        for _ in range(40):
            s = rng.random(23).astype(np.float32)
            lr.replay.add(state=s, action=int(rng.integers(7)), reward=float(rng.normal()),
                          next_state=rng.random(23).astype(np.float32),
                          terminal=float(rng.random() < 0.1))  # fmt: skip
        out.append(lr)
    return out


def test_batched_greedy_equals_per_agent():
    ls = learners()
    states = np.random.default_rng(1).random((50, U, 23)).astype(np.float32)
    g = BatchedGreedy([lr.q for lr in ls])
    q = g.q_values(states)
    for j, lr in enumerate(ls):
        with torch.no_grad():
            ref = lr.q(torch.as_tensor(states[:, j])).numpy()
        np.testing.assert_allclose(q[:, j], ref, rtol=1e-5, atol=1e-6)
        # greedy choices agree wherever the top two Q-values are not within rounding
        top2 = np.sort(ref, axis=1)[:, -2:]
        clear = top2[:, 1] - top2[:, 0] > 1e-5
        assert (g(states)[clear, j] == ref.argmax(axis=1)[clear]).all()


def test_batched_actor_equals_per_agent():
    pols = [make_policy("maddpg", j, 3, 4, AgentConfig()) for j in range(3)]
    obs = np.random.default_rng(2).random((20, 3, pols[0].state_size)).astype(np.float32)
    heading, distance = BatchedActor.from_policies(pols)(obs)
    for j, p in enumerate(pols):
        for r in range(20):
            h, d = u_to_heading_distance(p.learner.act_u(obs[r, j], explore=False), 20.0)
            assert heading[r, j] == pytest.approx(h, abs=1e-5)
            assert distance[r, j] == pytest.approx(d, abs=1e-5)


# ------------------------------------------------------------------ grouped DDQN training
def _transition(rng):
    return (rng.random(23).astype(np.float32), int(rng.integers(7)), float(rng.normal()),
            rng.random(23).astype(np.float32), bool(rng.random() < 0.1))  # fmt: skip


def _snapshot(lr: DDQN) -> list[torch.Tensor]:
    """Weights, target weights and (grouped or not) RMSprop square averages, copied."""
    out = [p.detach().clone() for p in (*lr.q.parameters(), *lr.q_target.parameters())]
    g = lr.seat.group
    if g is not None:
        out += [t[lr.seat.slot].clone() for w, b in g.SQ for t in (w, b)]
    else:
        out += [lr.optimizer.state[p]["square_avg"].clone() for p in lr.q.parameters()
                if p in lr.optimizer.state]  # fmt: skip
    return out


def _assert_close(a: DDQN, b: DDQN, exact: bool = False):
    assert a.grad_steps == b.grad_steps
    for x, y in zip(_snapshot(a), _snapshot(b), strict=True):
        if exact:
            assert torch.equal(x, y)
        else:
            torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-7)


def _feed(ref, grp, group, steps, skip, seed=0):
    """The same transitions to both; agent `skip[0]` stores nothing in steps `skip[1]` (a
    dead UAV): its slot must come out of those flushes bit-identical."""
    rng = np.random.default_rng(seed)
    idle_checked = 0
    for t in range(steps):
        idle = skip is not None and t in skip[1]
        for j in range(U):
            tr = _transition(rng)
            if idle and j == skip[0]:
                continue
            assert ref[j].observe(*tr) == grp[j].observe(*tr)
        before = _snapshot(grp[skip[0]]) if idle else None
        due = group.queued.copy()
        losses = group.flush()
        if idle and due.any():
            assert not due[skip[0]]
            for x, y in zip(before, _snapshot(grp[skip[0]]), strict=True):
                assert torch.equal(x, y)  # not due: weights, target, square_avg untouched
            assert np.isnan(losses[skip[0]])
            idle_checked += 1
        for j in range(U):
            if due[j]:
                assert losses[j] == pytest.approx(ref[j].last_loss, rel=1e-4)
    return idle_checked


def test_grouped_training_equals_the_per_agent_loop_with_an_idle_agent():
    c = cfg()
    ref = [DDQN(23, 7, c, seed=9, agent_id=j) for j in range(U)]
    grp = [DDQN(23, 7, c, seed=9, agent_id=j) for j in range(U)]
    start = [_snapshot(lr) for lr in grp]
    group = DdqnGroup(grp)
    checked = _feed(ref, grp, group, 40, skip=(2, range(20, 30)))
    assert checked == 10
    assert [lr.grad_steps for lr in grp] == [25, 25, 15, 25]  # learning from step 15 on
    for a, b, s0 in zip(ref, grp, start, strict=True):
        _assert_close(a, b)
        assert not torch.equal(s0[0], b.q.net[0].weight.detach())  # it did learn
    # the checkpointed optimiser state is the per-agent one
    sa, sb = ref[1].learner_state(), grp[1].learner_state()
    assert sa["optimizer"]["param_groups"] == sb["optimizer"]["param_groups"]
    for k, st in sa["optimizer"]["state"].items():
        assert st["step"] == sb["optimizer"]["state"][k]["step"] == 25
        torch.testing.assert_close(st["square_avg"], sb["optimizer"]["state"][k]["square_avg"])


def test_grouped_target_copy_follows_each_agents_own_count():
    c = cfg(target_period=4)
    grp = [DDQN(23, 7, c, seed=3, agent_id=j) for j in range(U)]
    group = DdqnGroup(grp)
    rng = np.random.default_rng(5)
    for t in range(36):
        for j in range(U):
            if j == 1 and t % 2:  # agent 1 stores every other step: its count lags
                continue
            grp[j].observe(*_transition(rng))
        group.flush()
        for lr in grp:
            online = [p.detach() for p in lr.q.parameters()]
            target = [p.detach() for p in lr.q_target.parameters()]
            same = all(torch.equal(a, b) for a, b in zip(online, target, strict=True))
            # equal at the start and after every 4th gradient step of that agent, only then
            assert same == (lr.grad_steps % 4 == 0), (t, lr.grad_steps)
    assert grp[0].grad_steps == 21 and grp[1].grad_steps < 21


def test_grouped_checkpoint_loads_into_a_per_agent_learner(tmp_path):
    c = cfg()
    grp = [DDQN(23, 7, c, seed=1, agent_id=j) for j in range(U)]
    group = DdqnGroup(grp)
    _feed([DDQN(23, 7, c, seed=1, agent_id=j) for j in range(U)], grp, group, 30, skip=None)
    path = tmp_path / "agent.pt"
    torch.save(grp[3].learner_state(), path)
    st = torch.load(path, weights_only=True)
    for key in ("q", "q_target"):  # the agent's own tensors, not the group's whole storage
        for v in st[key].values():
            assert v.untyped_storage().nbytes() == v.numel() * 4
    solo = DDQN(23, 7, c, seed=77, agent_id=3)
    solo.load_learner_state(st)
    solo.replay.load_arrays(grp[3].replay.to_arrays())  # beside the checkpoint, as train keeps it
    _assert_close(solo, grp[3], exact=True)
    assert torch.equal(solo.q.net[0].weight, group.P[0][0][3])  # the stacked slice it acts on
    # both go on from here, one alone and one in the group: the same learner
    rng = np.random.default_rng(8)
    for _ in range(6):
        tr = _transition(rng)
        solo.observe(*tr)
        for j in range(U):
            grp[j].observe(*(tr if j == 3 else _transition(rng)))
        group.flush()
    _assert_close(solo, grp[3])
    assert grp[3].greedy(tr[0]) == solo.greedy(tr[0])


def test_a_grouped_learner_acts_on_its_updated_weights_and_can_leave():
    c = cfg()
    grp = [DDQN(23, 7, c, seed=2, agent_id=j) for j in range(U)]
    group = DdqnGroup(grp)
    ref = DDQN(23, 7, c, seed=2, agent_id=0)
    rng = np.random.default_rng(1)
    for _ in range(20):
        tr = _transition(rng)
        for lr in (ref, grp[0]):
            lr.observe(*tr)
        # greedy flushes the queued step first: no explicit flush needed
        assert grp[0].greedy(tr[3]) == ref.greedy(tr[3])
        assert not group.pending
    with pytest.raises(RuntimeError, match="DdqnGroup"):
        grp[0].update(grp[0].replay.sample(16))
    before = [p.detach().clone() for net in (grp[0].q, grp[0].q_target) for p in net.parameters()]
    group.release()
    # its weights are its own now (a checkpoint of it holds one agent's), and unchanged
    after = [p for net in (grp[0].q, grp[0].q_target) for p in net.parameters()]
    for p, q in zip(after, before, strict=True):
        assert p.untyped_storage().nbytes() == p.numel() * p.element_size()
        assert torch.equal(p, q)
    batch = ref.replay.sample(16)
    grp[0].update(batch)  # its own torch RMSprop again, with the group's state
    ref.update(batch)
    _assert_close(ref, grp[0])


def test_a_group_refuses_learners_that_differ():
    ls = [DDQN(23, 7, cfg(), seed=0, agent_id=0), DDQN(23, 7, cfg(lr=1e-3), seed=0, agent_id=1)]
    with pytest.raises(ValueError, match="one cfg"):
        DdqnGroup(ls)
    ls = [DDQN(23, 7, cfg(), seed=0, agent_id=0), DDQN(5, 7, cfg(), seed=0, agent_id=1)]
    with pytest.raises(ValueError, match="one state_size"):
        DdqnGroup(ls)


TRAIN = ["uavs.count=4", "steps=24", "users.0.count=40", "users.1.count=40", "episodes=2",
         "method=cmad", "ddqn.batch_size=8", "ddqn.learning_starts=8", "ddqn.buffer_size=200",
         "ddqn.target_period=5"]  # fmt: skip


def _curves(path):
    with open(path / "curves.csv") as f:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)]


def _weights(path):
    return [lr.learner.q.state_dict() for lr in load_checkpoint(path / "checkpoint").policies()]


def test_grouped_train_is_reproducible_and_is_the_per_agent_training(tmp_path):
    """Same seed, same curves and weights bit-for-bit on the grouped path (the default).
    With epsilon 1 throughout both paths fly the same random moves, so the learners see the
    same transitions and the two trainings must end with the same networks to float
    rounding; on this CPU they come out bit-identical."""
    s = sc.load("paper-gmm", TRAIN)
    train(s, tmp_path / "a", progress=False, command="t")
    train(s, tmp_path / "b", progress=False, command="t")
    assert _curves(tmp_path / "a") == _curves(tmp_path / "b")
    for wa, wb in zip(_weights(tmp_path / "a"), _weights(tmp_path / "b"), strict=True):
        for k in wa:
            assert torch.equal(wa[k], wb[k]), k
    rnd = sc.load("paper-gmm", [*TRAIN, "ddqn.eps_end=1.0"])
    train(rnd, tmp_path / "g", progress=False, command="t")
    train(rnd, tmp_path / "p", progress=False, command="t", grouped=False)
    ck_g = load_checkpoint(tmp_path / "g" / "checkpoint")
    ck_p = load_checkpoint(tmp_path / "p" / "checkpoint")
    for pg, pp in zip(ck_g.policies(), ck_p.policies(), strict=True):
        assert pg.learner.grad_steps == pp.learner.grad_steps > 20
        _assert_close(pg.learner, pp.learner)
    cg, cp = _curves(tmp_path / "g"), _curves(tmp_path / "p")
    for a, b in zip(cg, cp, strict=True):
        assert a["energy_efficiency_bits_per_joule"] == b["energy_efficiency_bits_per_joule"]


def test_two_phase_swarm_equals_single_phase_with_a_group():
    """The in-process swarm's two phases (every agent stores, one stacked update, every agent
    acts) change when the updates run, not what they compute: driving the grouped learners
    from the ordinary one-phase loop (each flushes lazily before its greedy action) gives
    the same run bit-for-bit."""
    s = sc.load("paper-gmm", [*TRAIN, "episodes=1", "ddqn.eps_start=0.2", "ddqn.eps_end=0.2"])
    runs = []
    for two_phase in (True, False):
        pols = build_policies(s, 4, learn=True)
        group = DdqnGroup.of(pols)
        if two_phase:
            run = run_local(s, policies=pols, group=group)
        else:
            run = run_local(s, policies=pols)  # same group, flushed lazily by greedy()
            assert group.pending  # the last step's updates wait for a reader
            group.flush()
        assert all(p.learner.grad_steps > 10 for p in pols)
        runs.append((run.hub.counters.episode_summaries[-1], [_snapshot(p.learner) for p in pols]))
    assert runs[0][0] == runs[1][0]
    for a, b in zip(runs[0][1], runs[1][1], strict=True):
        for x, y in zip(a, b, strict=True):
            assert torch.equal(x, y)


def test_only_ddqn_methods_group():
    s = sc.load("paper-gmm", [*TRAIN, "method=maddpg"])
    assert DdqnGroup.of(build_policies(s, 4, learn=True)) is None
    s = sc.load("paper-gmm", TRAIN)
    pols = build_policies(s, 4, learn=True)
    with pytest.raises(ValueError, match="not these policies"):
        run_local(s, policies=pols, group=DdqnGroup.of(build_policies(s, 4, learn=True)))


def test_a_policy_acting_in_two_phases_acts_as_in_one():
    """Policy.prepare + act_prepared (the two-phase runtime) mean exactly act: the default
    split (random) and the DDQN one, fed the observations of a run."""
    s = sc.load("paper-gmm", [*TRAIN, "episodes=1", "ddqn.eps_start=0.5", "ddqn.eps_end=0.5"])
    pairs = [(make_policy(m, 1, 4, 7, s.agent), make_policy(m, 1, 4, 7, s.agent))
             for m in ("random", "mad")]  # fmt: skip
    for a, b in pairs:
        a.learning = b.learning = True
    acted = []

    def hook(hub, info):
        obs = hub.observations()[1]
        if obs.done:
            return
        for a, b in pairs:
            b.prepare(obs, {})
            acted.append((a.act(obs, {}), b.act_prepared(obs)))

    run_local(s, on_step=hook)
    assert len(acted) == 2 * 24 and all(x == y for x, y in acted)
    assert pairs[1][0].learner.grad_steps == pairs[1][1].learner.grad_steps > 10
    for p, _ in pairs:
        with pytest.raises(RuntimeError, match="without prepare"):
            p.act_prepared(obs=None)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_a_cuda_device_without_a_gpu_is_refused_naming_the_field():
    with pytest.raises(ConfigError, match=r"ddqn\.device = 'cuda': no CUDA device"):
        DDQN(23, 7, cfg(device="cuda"), seed=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_grouped_training_on_a_gpu_equals_the_cpu_loop():
    """`--device cuda` runs the same grouped code; it agrees with the CPU per-agent loop to
    float rounding (GPU kernels sum in another order)."""
    ref = [DDQN(23, 7, cfg(), seed=4, agent_id=j) for j in range(U)]
    gpu = [DDQN(23, 7, cfg(device="cuda"), seed=4, agent_id=j) for j in range(U)]
    group = DdqnGroup(gpu)
    _feed(ref, gpu, group, 30, skip=(1, range(18, 22)))
    for a, b in zip(ref, gpu, strict=True):
        assert a.grad_steps == b.grad_steps
        for x, y in zip(a.q.parameters(), b.q.parameters(), strict=True):
            torch.testing.assert_close(x.detach(), y.detach().cpu(), rtol=1e-4, atol=1e-6)
