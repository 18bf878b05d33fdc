"""ANR neighbour lists (docs/MODEL.md, Neighbours and telemetry)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from skycell.hub.neighbours import neighbour_lists, neighbourhood_score


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32), U=st.integers(1, 14), K=st.integers(0, 8))
def test_lists(seed, U, K):
    rng = np.random.default_rng(seed)
    R, rc = 3, 500.0
    pos = rng.uniform(0, 1000, (R, U, 3))
    alive = rng.random((R, U)) < 0.8
    ids, dist = neighbour_lists(pos, alive, rc, K)
    assert ids.shape == (R, U, K)
    for r in range(R):
        for j in range(U):
            got = [k for k in ids[r, j] if k >= 0]
            # -1 only as padding at the end
            assert list(ids[r, j, : len(got)]) == got
            d = np.linalg.norm(pos[r] - pos[r, j], axis=1)
            expect = (
                [k for k in np.argsort(d, kind="stable") if k != j and alive[r, k] and d[k] <= rc]
                if alive[r, j]
                else []
            )
            assert got == expect[:K]
            assert len(got) <= K and j not in got
            assert all(alive[r, k] and d[k] <= rc for k in got)
            assert all(np.diff(d[got]) >= 0)
            np.testing.assert_allclose(dist[r, j, : len(got)], d[got])


def test_dead_are_nobodys_neighbour_and_score():
    pos = np.array([[[0, 0, 100], [100, 0, 100], [0, 200, 100], [900, 900, 100]]], float)
    alive = np.array([[True, False, True, True]])
    ids, _ = neighbour_lists(pos, alive, 500.0, 6)
    assert list(ids[0, 0]) == [2, -1, -1, -1, -1, -1]
    assert (ids[0, 1] == -1).all()
    assert list(ids[0, 3]) == [-1] * 6
    score = np.array([[5, 7, 11, 13]])
    np.testing.assert_array_equal(neighbourhood_score(score, ids), [[16, 7, 16, 13]])
