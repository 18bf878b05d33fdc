"""The payloads of the hub's own channels for one chunk: /world and /metrics packed for all its
steps at once (hub/recording/layout.py), and /telemetry grouped by step.

/metrics holds the world's own figures, read from what the hub copied each step: StepInfo for
the step's own values (rates, energy, coverage, scores, alive) and the world's EpisodeMetrics
(hub/metrics.py) for the running ones (steps, per-UAV bit and energy sums, connected
user-steps, the load-fairness sum, deaths). Jain's indices are hub/metrics.py's own functions
applied to those arrays, and the quotients follow EpisodeMetrics.summary, so at an episode's
last step the record equals the episode's summary: no second implementation of the metrics
lives here to drift from the first.
"""

from __future__ import annotations

import operator
from collections.abc import Callable
from typing import Any

import numpy as np

from skycell.hub.metrics import jain, jain_counts
from skycell.hub.recording.layout import METRICS_LAYOUT, world_layout

# telemetry links (sender, receiver, payload bytes, wire bytes), summed in C
_PAYLOAD, _WIRE = operator.itemgetter(2), operator.itemgetter(3)

# the world's running metrics (hub/metrics.py EpisodeMetrics, run 0) the hub copies per step
# beside StepInfo's arrays: per-UAV bit and energy sums, each user's connected steps, and
# `running` = (steps, connected user-steps, load-fairness sum, deaths)
RUNNING_ARRAYS = ("rate_sum", "energy_sum", "connected_steps", "running")
RUNNING = ("steps", "connected", "load", "deaths")


def running_fields(metrics: Any) -> list[tuple[str, str, tuple[int, ...]]]:
    """(name, dtype, shape of one step) of the running metrics' buffers."""
    return [
        ("rate_sum", "<f8", (metrics.U,)),
        ("energy_sum", "<f8", (metrics.U,)),
        ("connected_steps", "<f8", (metrics.N,)),
        ("running", "<f8", (len(RUNNING),)),
    ]


def copy_running(metrics: Any, bufs: dict[str, np.ndarray], i: int) -> None:
    """Row i of the running buffers from the world's EpisodeMetrics (run 0), as they are."""
    bufs["rate_sum"][i] = metrics.rate_sum[0]
    bufs["energy_sum"][i] = metrics.energy_sum[0]
    bufs["connected_steps"][i] = metrics.connected_steps[0]
    bufs["running"][i] = (
        metrics.steps,
        metrics.connected_sum[0],
        metrics.fairness_load_sum[0],
        metrics.deaths[0],
    )


def world_payloads(bufs: dict[str, np.ndarray], ep: np.ndarray, step: np.ndarray, dt: float):
    """(k, size) uint8: the /world records of a chunk's k steps."""
    layout = world_layout(
        bufs["pos"].shape[1], bufs["neighbours"].shape[-1], bufs["serving"].shape[-1]
    )
    return layout.pack(
        {
            "episode": ep,
            "step": step,
            "t": step * dt,
            "pos": bufs["pos"],
            "alive": bufs["alive"],
            "executed": bufs["executed"],
            "score": bufs["score"],
            "rate": bufs["rate"],
            "energy": bufs["energy"],
            "energy_used": bufs["energy_used"],
            "energy_left": bufs["energy_left"],
            "neighbours": bufs["neighbours"],
            "user_pos": bufs["user_pos"],
            "serving": bufs["serving"],
        }
    )


def metrics_payloads(
    bufs: dict[str, np.ndarray], ep: np.ndarray, step: np.ndarray, dt: float
) -> np.ndarray:
    """(m, size) uint8: the /metrics records of the chunk's steps >= 1, in order."""
    rows = np.flatnonzero(step >= 1)
    m = len(rows)
    if not m:
        return np.zeros((0, METRICS_LAYOUT.size), dtype=np.uint8)
    b = {k: v[rows] for k, v in bufs.items()}
    alive, score = b["alive"], b["score"]
    n_users = b["serving"].shape[-1]
    steps, connected, load, deaths = (b["running"][:, i] for i in range(len(RUNNING)))
    bits = b["rate"].sum(axis=1) * dt
    energy_j = b["energy"].sum(axis=1)
    total_bits = b["rate_sum"].sum(axis=1)  # EpisodeMetrics.total_bits
    total_j = b["energy_sum"].sum(axis=1)  # EpisodeMetrics.total_energy
    with np.errstate(divide="ignore", invalid="ignore"):
        return METRICS_LAYOUT.pack(
            {
                "episode": ep[rows],
                "step": step[rows],
                "t": step[rows] * dt,
                "coverage_pct": 100.0 * b["coverage"],
                "coverage_pct_mean": 100.0 * (connected / n_users) / steps,
                "bits": bits,
                "energy_j": energy_j,
                "ee": np.where(energy_j > 0, bits / np.where(energy_j > 0, energy_j, 1.0), 0.0),
                "bits_total": total_bits,
                "energy_total_j": total_j,
                "ee_total": np.where(
                    total_j > 0, total_bits / np.where(total_j > 0, total_j, 1.0), 0.0
                ),
                "fairness_users": jain_counts(b["connected_steps"]),
                "fairness_load": jain(score, alive),
                "fairness_load_mean": load / steps,
                "alive": np.count_nonzero(alive, axis=1),
                "deaths": deaths,
            }
        )


class TelemetryGroups:
    """Telemetry rows (episode, step, sender, receiver, payload bytes, wire bytes) grouped by
    step until the step is over; then one /telemetry record per step. Rows may come late and
    out of order (a Zenoh agent reports every 20 steps): each record is placed at its own
    step's world index, counted back from a reference step."""

    def __init__(self, steps: int, pack: Callable[[Any], bytes]):
        self.steps = int(steps)  # steps per episode (0: unknown)
        self._pack = pack
        self._tel: dict[tuple[int, int], list[list[int]]] = {}

    def add(
        self, rows: np.ndarray, before: tuple[int, int] | None, ref: tuple[int, int], g: int
    ) -> list[tuple[bytes, int]]:
        """Rows grouped by (episode, step), then a /telemetry record and its world index for
        every step before `before` (None: all). `ref` is the (episode, step) of world index
        `g`: a record's world index counts back from it (episodes are `steps` + 1 records
        long), so rows reported late, even from an earlier episode, get the publish time of
        their own step."""
        tel = self._tel
        if len(rows):
            got = rows.tolist()
            if (rows[:, :2] == rows[0, :2]).all():  # the usual: all of one step
                tel.setdefault((got[0][0], got[0][1]), []).extend(r[2:] for r in got)
            else:
                for r in got:
                    tel.setdefault((r[0], r[1]), []).append(r[2:])
        done = sorted(k for k in tel if before is None or k < before)
        out = []
        per = self.steps + 1 if self.steps > 0 else 0
        for ep, st in done:
            links = tel.pop((ep, st))
            rec = {
                "episode": ep,
                "step": st,
                "links": links,
                "messages": len(links),
                "payload_bits": 8 * sum(map(_PAYLOAD, links)),
                "wire_bits": 8 * sum(map(_WIRE, links)),
            }
            back = ref[1] - st + (ref[0] - ep) * per if per or ep == ref[0] else 0
            out.append((self._pack(rec), min(max(g - back, 0), g)))
        return out
