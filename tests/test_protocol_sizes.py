"""Telemetry sizes computed from field widths equal the codec's encoded bytes."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from skycell.protocol.codec import encode
from skycell.protocol.messages import Telemetry
from skycell.protocol.sizes import telemetry_sizes, uint_size

small = st.integers(min_value=0, max_value=70_000)


@given(
    sender=st.integers(0, 300),
    episode=small,
    step=small,
    score=small,
    energy=st.floats(0, 1e6, allow_nan=False),
    n_la=st.sampled_from([0, 2, 3]),
    score_free=small,
)
@settings(max_examples=300, deadline=None)
def test_sizes_match_the_codec(sender, episode, step, score, energy, n_la, score_free):
    tel = Telemetry(
        sender=sender,
        episode=episode,
        step=step,
        pos=(1.0, 999.5, 50.0),
        score=score,
        energy=energy,
        last_action=(0.5,) * n_la,
        score_free=score_free,
    )
    assert telemetry_sizes(sender, episode, step, score, n_la, score_free) == len(encode(tel))


def test_uint_widths_at_the_boundaries():
    xs = np.array([0, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32])
    assert uint_size(xs).tolist() == [1, 1, 2, 2, 3, 3, 5, 5, 9]


def test_sizes_broadcast_over_arrays():
    score = np.array([[0, 200, 70000]])
    out = telemetry_sizes(np.arange(3)[None, :], 0, 5, score)
    expected = [
        len(
            encode(
                Telemetry(
                    sender=j,
                    episode=0,
                    step=5,
                    pos=(0.0, 0.0, 0.0),
                    score=int(score[0, j]),
                    energy=1.0,
                )
            )
        )
        for j in range(3)
    ]
    assert out.tolist() == [expected]
