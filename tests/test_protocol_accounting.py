"""Wire model and Ledger: every view of the counts agrees, and merging adds."""

from __future__ import annotations

import json
import random

import pytest

from skycell.protocol.accounting import Ledger, paper_bound_bits, wire_bytes
from skycell.protocol.bus import LocalBus
from skycell.protocol.codec import decode, encode, encoded_size
from skycell.protocol.keys import Keys
from skycell.protocol.messages import Telemetry


def test_wire_formula():
    assert wire_bytes(32, "sc/t/3") == 32 + 6 + 7
    assert wire_bytes(127, "k") == 127 + 1 + 7
    assert wire_bytes(128, "k") == 128 + 1 + 7 + 1  # the 128-byte threshold
    assert wire_bytes(129, "k") == 129 + 1 + 7 + 1
    assert wire_bytes(0, "k") == 8
    assert wire_bytes(10, "k", attachment_len=4) == 10 + 1 + 7 + 4 + 2


def test_paper_bound():
    assert paper_bound_bits(7, 256) == 6 * 256
    assert paper_bound_bits(1, 256) == 0
    with pytest.raises(ValueError):
        paper_bound_bits(0, 8)


def _run(n_agents: int, steps: int, episode: int, seed: int) -> tuple[list[Ledger], int, int]:
    """A toy swarm: each agent sends telemetry to random neighbours, over the LocalBus, keeping
    its own Ledger of what it sent. Returns ledgers, total payload bytes and wire bytes seen."""
    rng = random.Random(seed)
    keys = Keys()
    bus = LocalBus()
    ledgers = [Ledger() for _ in range(n_agents)]
    eps = [bus.endpoint(f"agent{j}") for j in range(n_agents)]
    got: list[Telemetry] = []
    for k in range(n_agents):
        eps[k].subscribe(keys.telemetry(k), lambda key, b: got.append(decode(b)))
    payload = wire = 0
    for t in range(steps):
        for j in range(n_agents):
            others = [k for k in range(n_agents) if k != j]
            for k in rng.sample(others, rng.randint(0, len(others))):
                m = Telemetry(
                    j,
                    episode,
                    t,
                    (rng.uniform(0, 1000),) * 3,
                    rng.randint(0, 400),
                    rng.uniform(0, 200),
                    (1.0, 2.0) if rng.random() < 0.5 else (),
                )
                data = encode(m)
                key = keys.telemetry(k)
                eps[j].publish(key, data)
                ledgers[j].record(episode, t, j, k, len(data), key)
                payload += encoded_size(m)
                wire += wire_bytes(len(data), key)
        bus.pump()
    assert len(got) == sum(led.totals()["messages"] for led in ledgers)
    assert sum(bus.bytes_published.values()) == payload
    assert sum(bus.wire_bytes_published.values()) == wire
    return ledgers, payload, wire


def test_ledger_equals_sum_of_encoded_sizes_and_views_agree():
    ledgers, payload, wire = _run(6, 20, 0, seed=1)
    hub = Ledger.merged(ledgers)
    tot = hub.totals()
    assert tot["payload_bits"] == 8 * payload and tot["wire_bits"] == 8 * wire
    for view in (
        list(hub.per_link().values()),
        hub.per_step(),
        list(hub.per_episode().values()),
    ):
        for f in ("messages", "payload_bits", "wire_bits"):
            assert sum(r[f] for r in view) == tot[f]
    agents = hub.per_agent()
    for side in ("sent", "received"):
        for f in ("messages", "payload_bits", "wire_bits"):
            assert sum(r[f"{side}_{f}"] for r in agents.values()) == tot[f]
    # per agent sent == sum of its outgoing links; received == incoming
    links = hub.per_link()
    for a, row in agents.items():
        assert row["sent_payload_bits"] == sum(
            v["payload_bits"] for (s, _), v in links.items() if s == a
        )
        assert row["received_wire_bits"] == sum(
            v["wire_bits"] for (_, r), v in links.items() if r == a
        )
    # each agent's own ledger holds exactly its sent traffic
    for j, led in enumerate(ledgers):
        assert set(led.per_agent()) - {j} == set(r for (_, r) in led.per_link())
        assert led.totals()["payload_bits"] == agents[j]["sent_payload_bits"]
    bpus = hub.bits_per_uav_per_step(n_agents=6, n_steps=20)
    assert bpus["payload_bits"] == pytest.approx(8 * payload / 120)
    # the peak per UAV and step bounds the mean, and is at most (U - 1) E_max
    peaks = hub.peak_bits_per_uav_step()
    assert max(p["payload_bits"] for p in peaks.values()) >= bpus["payload_bits"]
    assert all(p["payload_bits"] <= paper_bound_bits(6, 8 * 42) for p in peaks.values())


def test_merge_is_additive_and_serialisable():
    a, _, _ = _run(4, 5, 0, seed=2)
    b, _, _ = _run(4, 7, 1, seed=3)
    la, lb = Ledger.merged(a), Ledger.merged(b)
    both = Ledger.merged([la, lb])
    for f in ("messages", "payload_bits", "wire_bits"):
        assert both.totals()[f] == la.totals()[f] + lb.totals()[f]
    links = both.per_link()
    for k in set(la.per_link()) | set(lb.per_link()):
        for f in ("messages", "payload_bits", "wire_bits"):
            assert links[k][f] == la.per_link().get(k, {}).get(f, 0) + lb.per_link().get(k, {}).get(
                f, 0
            )
    assert both.per_step() == la.per_step() + lb.per_step()  # episodes 0 then 1
    # an agent's ledger crosses a process boundary as plain data
    again = Ledger.from_dict(json.loads(json.dumps(both.to_dict())))
    assert again.per_step() == both.per_step() and again.per_agent() == both.per_agent()
    assert again.peak_bits_per_uav_step() == both.peak_bits_per_uav_step()


def test_per_step_rows():
    led = Ledger()
    led.record(0, 3, 0, 1, 32, "sc/t/1")
    led.record(0, 3, 0, 2, 32, "sc/t/2")
    led.record(0, 5, 1, 0, 200, "sc/t/0")
    assert led.per_step() == [
        {"episode": 0, "step": 3, "messages": 2, "payload_bits": 512, "wire_bits": 8 * 2 * 45},
        {"episode": 0, "step": 5, "messages": 1, "payload_bits": 1600, "wire_bits": 8 * 214},
    ]
    assert led.peak_bits_per_uav_step() == {
        0: {"payload_bits": 512, "wire_bits": 720},
        1: {"payload_bits": 1600, "wire_bits": 1712},
    }
    assert led.bits_per_uav_per_step() == {
        "payload_bits": (512 + 1600) / 4,
        "wire_bits": 8 * (90 + 214) / 4,
    }


def test_record_matches_a_naive_recount_also_after_merges():
    """`record` (the inlined hot path, with its per-link cell cache) against counts kept
    naively, with merges in between that create cells the cache has not seen."""
    rng = random.Random(7)
    led = Ledger()
    links: dict = {}
    sent: dict = {}
    recv: dict = {}
    steps: dict = {}
    peak: dict = {}
    cur: dict = {}

    def add(ep, st, s, r, p, w):
        for d, k in ((links, (s, r)), (sent, s), (recv, r), (steps, (ep, st))):
            m, pp, ww = d.get(k, (0, 0, 0))
            d[k] = (m + 1, pp + p, ww + w)
        c = cur.get(s)
        c = [ep, st, 0, 0] if c is None or c[:2] != [ep, st] else c
        c[2] += p
        c[3] += w
        cur[s] = c
        pk = peak.get(s, (0, 0))
        peak[s] = (max(pk[0], c[2]), max(pk[1], c[3]))

    for ep in range(3):
        for st in range(rng.randrange(1, 40)):
            for _ in range(rng.randrange(0, 10)):
                s, r = rng.randrange(5), rng.randrange(5)
                p = rng.choice([0, 30, 127, 128, 400])
                att = rng.choice([0, 0, 16])
                key = f"sc/t/{r}"
                led.record(ep, st, s, r, p, key, att)
                add(ep, st, s, r, p, wire_bytes(p, key, att))
            if rng.random() < 0.1:  # a merge brings links the cache has not seen
                other = Ledger()
                s, r = rng.randrange(5, 7), rng.randrange(5)
                other.record(ep, st, s, r, 30, f"sc/t/{r}")
                led.merge(other)
                add(ep, st, s, r, 30, wire_bytes(30, f"sc/t/{r}"))
    bits = lambda m, p, w: {"messages": m, "payload_bits": 8 * p, "wire_bits": 8 * w}  # noqa: E731
    assert led.per_link() == {k: bits(*v) for k, v in sorted(links.items())}
    for a, row in led.per_agent().items():
        assert {k[5:]: v for k, v in row.items() if k.startswith("sent_")} == bits(
            *sent.get(a, (0, 0, 0))
        )
        assert {k[9:]: v for k, v in row.items() if k.startswith("received_")} == bits(
            *recv.get(a, (0, 0, 0))
        )
    assert led.per_step() == [
        {"episode": e, "step": t, **bits(*v)} for (e, t), v in sorted(steps.items()) if v[0]
    ]
    tot = [sum(v[i] for v in links.values()) for i in range(3)]
    assert led.totals() == {"payload_bits": 8 * tot[1], "wire_bits": 8 * tot[2],
                            "messages": tot[0]}  # fmt: skip
    assert led.peak_bits_per_uav_step() == {
        s: {"payload_bits": 8 * p, "wire_bits": 8 * w} for s, (p, w) in sorted(peak.items())
    }
