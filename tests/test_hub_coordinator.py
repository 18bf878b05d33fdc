"""The hub's per-step observations: the batched builder gives exactly what reading the step's
arrays element by element gives (the reference below is the builder it replaced)."""

from __future__ import annotations

import numpy as np
import pytest

from skycell.hub.coordinator import Coordinator
from skycell.hub.world import World
from skycell.protocol import keys
from skycell.protocol.codec import encode
from skycell.protocol.messages import Action, Observation
from skycell.tools import scenario as sc


def reference_observation(c: Coordinator, j: int) -> Observation:
    info = c.info
    alive = info.alive[0]
    if c.topology == "global":
        neighbours = tuple(int(k) for k in np.flatnonzero(alive) if k != j) if alive[j] else ()
        audience = neighbours
    else:
        row = info.neighbours[0, j]
        neighbours = tuple(int(k) for k in row[row >= 0])
        audience = tuple(int(i) for i in range(c.world.U) if i != j and j in info.neighbours[0, i])
    if c.absent:
        neighbours = tuple(k for k in neighbours if k not in c.absent)
        audience = tuple(k for k in audience if k not in c.absent)
    return Observation(
        episode=c.episode,
        step=int(info.step),
        agent=j,
        pos=tuple(float(v) for v in info.pos[0, j]),
        score=int(info.score[0, j]),
        energy=float(info.energy[0, j]),
        energy_used=float(info.energy_used[0, j]),
        energy_left=float(info.energy_left[0, j]),
        alive=bool(alive[j]),
        executed=bool(info.executed[0, j]),
        neighbours=neighbours,
        audience=audience,
        neighbourhood_score=int(info.neighbourhood_score[0, j]),
        score_free=int(info.score_free[0, j]),
        fairness_free=float(info.fairness_free[0]),
        n_users=int(c.world.N),
        done=bool(info.step >= c.steps),
    )


@pytest.mark.parametrize("topology", ["anr", "global"])
@pytest.mark.parametrize("extra", [[], ["comms.range_m=250", "comms.max_neighbours=2"]])
def test_observations_equal_the_elementwise_reference(topology, extra):
    s = sc.load(
        "paper-gmm",
        ["steps=30", "episodes=1", "users.0.count=40", "users.1.count=40", "uavs.count=9", *extra],
    )
    sent: list[tuple[str, bytes]] = []
    c = Coordinator(World(s.world, seeds=[3]), 1, lambda k, p: sent.append((k, p)), topology)
    rng = np.random.default_rng(0)
    c.start_episode()
    checked = 0
    while not c.finished:
        if c.info.step == 10:
            c.mark_absent(4)
        if c.info.step == 20:
            c.mark_present(4)
            c.mark_absent(0)
        ref = [reference_observation(c, j) for j in range(c.world.U)]
        assert c.observations() == ref
        assert [c.observation(j) for j in range(c.world.U)] == ref
        published = [p for k, p in sent[-c.world.U :]]
        if c.info.step not in (10, 20):  # absence marked after the publish: next step
            assert published == [encode(o) for o in ref]
        checked += 1
        for j in sorted(c.pending):  # random discrete moves, through the public path
            act = Action(agent=j, episode=c.episode, step=int(c.info.step),
                         index=int(rng.integers(7)))  # fmt: skip
            c.on_action(keys.action(j), encode(act))
        assert c.ready
        c.advance()
    assert checked == 31
