"""Encoded sizes of telemetry messages, computed for whole arrays without encoding them.

The vectorised evaluator runs thousands of runs without a bus, yet reports the control
overhead those runs would have sent, to the byte. A Telemetry message is the msgpack array
[tag, version, sender, episode, step, [x, y, h], score, energy, [last_action...],
score_free] with float32 floats, so its size depends only on the widths msgpack gives the
non-negative integers; tests hold this against `codec.encode`.
"""

from __future__ import annotations

import numpy as np

FLOAT32 = 5  # 0xca + 4 bytes


def uint_size(x) -> np.ndarray:
    """msgpack bytes of non-negative integers: positive fixint, uint8/16/32/64."""
    x = np.asarray(x, dtype=np.int64)
    return np.select([x < 128, x < 256, x < 65536, x < 2**32], [1, 2, 3, 5], default=9).astype(
        np.int64
    )


def array_header(n) -> np.ndarray:
    n = np.asarray(n, dtype=np.int64)
    return np.where(n < 16, 1, np.where(n < 65536, 3, 5))


def telemetry_sizes(sender, episode, step, score, n_last_action=0, score_free=0) -> np.ndarray:
    """Payload bytes of Telemetry messages with these fields (broadcast together)."""
    n_la = np.asarray(n_last_action, dtype=np.int64)
    return (
        1  # fixarray of 10
        + 1  # tag
        + 1  # schema version
        + uint_size(sender)
        + uint_size(episode)
        + uint_size(step)
        + 1
        + 3 * FLOAT32  # pos
        + uint_size(score)
        + FLOAT32  # energy
        + array_header(n_la)
        + FLOAT32 * n_la
        + uint_size(score_free)
    )
