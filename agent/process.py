"""`skycell agent`: one UAV's agent as its own OS process on Zenoh (docs/ZENOH.md).

It joins the hub (Join until Welcome), builds its policy from the Welcome (method, the run
seed through `protocol.swarm.agent_seed`, the agents' config and the swarm's timing from the
Welcome's scenario mapping through `protocol.config.from_mapping`, the world model a checkpoint
must match from its "world_model") or from a checkpoint, subscribes to its observation and
telemetry keys, makes sure the agents it will send telemetry to are reachable, then declares
its liveliness token: that is "ready" for the hub. From then on it talks to the hub
(observations in, actions out) and to its neighbours (telemetry, directly) only, driven by
`AgentMachine` on the main thread.

Every `REPORT_EVERY_STEPS` steps (and at each episode's end, and at least every second) it
sends the hub the rows of the telemetry it put since the last time, just before that step's
action (protocol/reports.py): that is how the hub's recording holds the telemetry that never
passes through it.

It leaves when the hub says End (after sending the hub its ledger of what it sent), on
SIGTERM/SIGINT (ledger and Leave first), or when the hub's liveliness token has been gone for
`HUB_GRACE_S` (the hub died: nothing left to do).

This module knows the agent and the protocol only: it never imports hub/ (the world) or
tools/ (the CLI). The `skycell agent` front (tools/swarm/processes.py) parses the flags and calls
`run_agent`; the fork server that starts agents quickly is tools/forkserver.py.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from skycell.protocol import keys as K
from skycell.protocol.bounds import Bounds
from skycell.protocol.codec import encode
from skycell.protocol.config import ConfigError, from_mapping
from skycell.protocol.errors import ProtocolError
from skycell.protocol.member import (
    Stop,
    StopReason,
    fast_exit,
    on_stop_signals,
    open_member,
    set_title,
)
from skycell.protocol.messages import End, Join, Leave, Welcome
from skycell.protocol.rejects import RejectLog
from skycell.protocol.reports import REPORT_EVERY_S, REPORT_EVERY_STEPS, encode_report
from skycell.protocol.security import (
    CredentialError,
    default_endpoint,
    from_args,
)
from skycell.protocol.swarm import SwarmConfig
from skycell.protocol.zenoh_bus import ZenohBus

log = logging.getLogger("skycell.agent")

JOIN_EVERY_S = 0.5
HUB_GRACE_S = 2.0  # the hub's token gone this long: the hub is dead, leave
MESH_WAIT_S = 2.0  # after this, wait only for the telemetry peers that are alive


class AgentProcess:
    """One agent's membership and steps on an open `ZenohBus`; `args` carries the
    `skycell agent` flags (tools/swarm/processes.py)."""

    def __init__(self, bus: ZenohBus, args: argparse.Namespace, secure_id: int | None = None):
        self.bus = bus
        # secure swarm (protocol/security.py): the id is the certificate's, joins go on its own
        # key, telemetry keys name the sender too
        self.secure_id = secure_id
        self.join_key = K.Keys(args.prefix).join()  # secure: its own, set in `join`
        self.tel_out: dict[str, str] = {}  # telemetry key -> the key it goes on (secure)
        self.args = args
        self.prefix = args.prefix
        self.keys = K.Keys(self.prefix)
        self.zid = bus.zid
        self.att = self.zid.encode("ascii")
        self.rejects = RejectLog()
        self.welcome: Welcome | None = None
        self.machine: Any = None
        self.stop_reason: StopReason | None = None
        self.hub_seen = False
        self.hub_gone_at: float | None = None
        self.live_peers: set[int] = set()
        self.ended = False
        self.deadline = 0.0
        self.t_obs = 0.0
        self.timing = {"compute_s": 0.0, "telemetry_wait_s": 0.0, "steps": 0}
        self.report_seq = 0  # reports sent (batches and the final one)
        self.reported_through = (-1, -1)  # the (episode, step) the batches cover so far
        self.report_at = float("inf")  # when the last batch went (none before step 0)
        self.final_sent = False

    # ---- membership ---------------------------------------------------------------------
    def on_hub_live(self, key: str, alive: bool) -> None:
        if alive:
            self.hub_seen = True
            self.hub_gone_at = None
        elif self.hub_gone_at is None:
            self.hub_gone_at = time.monotonic()
            # after End the hub leaving is the normal end of the run, not news
            (log.debug if self.ended else log.warning)("hub token gone")

    def on_peer_live(self, key: str, alive: bool) -> None:
        j = self.keys.agent_of(key, "l")
        if j is None:
            return
        (self.live_peers.add if alive else self.live_peers.discard)(j)

    def on_welcome(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        w = self.rejects.safe_decode(payload, expect=Welcome, source=key)
        if w is None or w.session != self.zid or self.welcome is not None:
            return
        self.welcome = w

    def join(self) -> Welcome:
        b, k = self.bus, self.keys
        b.watch_liveliness(k.hub_live(), self.on_hub_live)
        b.watch_liveliness(k.all_live(), self.on_peer_live)
        mine = self.zid if self.secure_id is None else str(self.secure_id)
        b.subscribe_sample(k.welcome(mine), self.on_welcome)
        wanted = self.args.want_id
        id_file = Path(self.args.id_file) if self.args.id_file else None
        if self.secure_id is not None:
            if wanted >= 0 and wanted != self.secure_id:
                raise ConfigError(
                    "--want-id", wanted, f"the certificate is agent-{self.secure_id}'s: that id"
                )
            wanted = self.secure_id
            self.join_key = k.join_as(wanted)
        elif wanted < 0 and id_file is not None and id_file.is_file():
            try:
                wanted = int(id_file.read_text().strip())
            except ValueError:
                wanted = -1
        msg = encode(Join(session=self.zid, method=self.args.method or "any", wanted=wanted))
        t_end = time.monotonic() + self.args.join_timeout
        next_join = 0.0
        while self.welcome is None:
            self._check_stop()
            now = time.monotonic()
            if now > t_end:
                raise TimeoutError(f"no Welcome from the hub within {self.args.join_timeout} s")
            if now >= next_join:
                b.publish(self.join_key, msg, attachment=self.att)
                next_join = now + JOIN_EVERY_S
            b.pump(0.05)
        if id_file is not None:
            id_file.parent.mkdir(parents=True, exist_ok=True)
            id_file.write_text(str(self.welcome.agent))
        return self.welcome

    def _shipped(self, w: Welcome) -> str | None:
        """The shipped agents' folder where the hub's scenario fits them (agent/shipped.py),
        unless --untrained; logged either way, so a swarm never flies untrained networks
        unannounced."""
        from skycell.agent import shipped
        from skycell.agent.methods import LEARNERS

        if getattr(self.args, "untrained", False) or w.method not in LEARNERS:
            return None
        if self.args.learn:
            log.warning("agent %d: --learn: the shipped agents fly but cannot learn; "
                        "learning from an untrained network", w.agent)  # fmt: skip
            return None
        scenario = w.scenario
        if getattr(self.args, "reward", None):  # --reward picks the set, whatever the hub's
            picked = shipped.REWARD_SETS[self.args.reward].get(w.method)
            scenario = shipped.with_reward(w.method, w.scenario, picked)
        found, why = shipped.find(w.method, scenario, _welcome_part(w, "world_model"))
        if found is None:
            log.warning("agent %d: %s; flying an untrained network", w.agent, why)
            return None
        print(f"agent {w.agent}: flying {found.describe()}", file=sys.stderr, flush=True)
        return str(found.path)

    def build(self, w: Welcome) -> None:
        from skycell.agent.config import AgentConfig
        from skycell.agent.methods import make_policy
        from skycell.agent.runtime import AgentMachine
        from skycell.protocol.swarm import agent_seed

        agent_cfg = from_mapping(AgentConfig, _welcome_part(w, "agent"), "agent", "Welcome")
        swarm = from_mapping(SwarmConfig, _welcome_part(w, "swarm"), "swarm", "Welcome")
        j, n = w.agent, w.n_agents
        set_title(f"skycell agent {j}")
        checkpoint = self.args.checkpoint or self._shipped(w)
        if checkpoint:
            from skycell.agent.checkpoint import load_checkpoint

            ck = load_checkpoint(
                checkpoint,
                expect_method=w.method,
                n_agents=n,
                agents=[j],
                world_model=_welcome_part(w, "world_model"),
                allow_model_mismatch=getattr(self.args, "allow_model_mismatch", False),
            )
            if self.args.learn:
                ck.refuse_learning()
                ck.refuse_other_reward(agent_cfg)
            policy = ck.policy(j)
        else:
            policy = make_policy(w.method, j, n, agent_seed(w.seed, j), agent_cfg)
        policy.learning = bool(self.args.learn)
        self.machine = AgentMachine(
            policy, self._send, n, prefix=self.prefix, rejects=self.rejects,
            bounds=Bounds.from_welcome(w.scenario),
        )  # fmt: skip
        self.machine.ledger.rows = []  # every telemetry put, as a row, until it is reported
        # a batch goes at the latest once it holds REPORT_EVERY_STEPS steps' worth of rows, so
        # no report is longer than the hub's bound (protocol/reports.report_max_bytes)
        self.rows_cap = REPORT_EVERY_STEPS * max(n - 1, 1)
        self.report_key = self.keys.report(j)
        self.action_key = self.keys.action(j)
        self.tel_deadline = swarm.telemetry_deadline_s
        b, k = self.bus, self.keys
        b.subscribe_sample(k.obs(j), self.on_obs)
        if self.secure_id is None:
            b.subscribe_sample(k.telemetry(j), self.on_tel)
        else:
            # the key's sender is vouched for by the access control; the payload must agree
            self.tel_out = {k.telemetry(i): k.telemetry_from(i, j) for i in range(n) if i != j}
            self.tel_senders = {k.telemetry_from(j, i): i for i in range(n) if i != j}
            b.subscribe_sample(k.telemetry_for(j), self.on_tel_secure)
        b.subscribe_sample(k.end(), self.on_end)
        b.publisher(self.action_key)
        if policy.sends != "none":
            self._wait_mesh(j, n)
        b.declare_token(k.live(j))
        log.info("agent %d ready (session %s)", j, self.zid)

    def _wait_mesh(self, j: int, n: int) -> None:
        """Until every other agent's telemetry subscriber is known to this session (after
        MESH_WAIT_S: every alive one's), so the first telemetry of step 0 is not lost."""
        b = self.bus
        others = [i for i in range(n) if i != j]
        for i in others:
            b.publisher(self.tel_key(i))
        t0 = time.monotonic()
        t_end = t0 + self.args.join_timeout
        while True:
            self._check_stop()
            b.pump(0.01)
            missing = [i for i in others if not b.matching(self.tel_key(i))]
            if not missing:
                return
            now = time.monotonic()
            log.debug("mesh: missing %s peers %s", missing, len(b.peers()))
            if now - t0 > MESH_WAIT_S and not (set(missing) & self.live_peers):
                return
            if now > t_end:
                log.warning("telemetry peers %s unreachable; going on", missing)
                return

    # ---- the step -----------------------------------------------------------------------
    def _send(self, key: str, payload: bytes) -> None:
        if key == self.action_key:
            obs = self.machine.obs  # the step this action answers (telemetry already put)
            now = time.monotonic()
            if now < self.report_at:  # the first step: the clock starts here
                self.report_at = now
            if obs is not None and (
                obs.done
                or (obs.step + 1) % REPORT_EVERY_STEPS == 0
                or now - self.report_at >= REPORT_EVERY_S
                or len(self.machine.ledger.rows) >= self.rows_cap
            ):
                self.report_rows((obs.episode, obs.step))
            self.bus.publish(key, payload, attachment=self.att)
        else:  # telemetry: on the key naming this agent as its sender, in a secure swarm
            self.bus.publish(self.tel_out.get(key, key), payload)

    def report_rows(self, through: tuple[int, int]) -> None:
        """A batch of telemetry rows for the hub's recording, all of them through step
        `through`. Put before the action, on the same link: the hub has it by the time it
        has the step's last action, so one step's rows of every agent usually go into one
        /telemetry record. Nothing to say, nothing sent."""
        self.report_at = time.monotonic()
        led = self.machine.ledger
        rows = led.rows
        if not rows:
            return
        led.rows = []
        self.reported_through = through
        data = encode_report(
            "telemetry", self.machine.agent_id, self.zid, self.report_seq, through, rows
        )
        self.report_seq += 1
        self.bus.publish(self.report_key, data, attachment=self.att)

    def on_obs(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        if self.ended:  # Zenoh may deliver End before the last observation (another key):
            return  # the run is over, and telemetry put now would miss the final report
        t = time.perf_counter()
        m = self.machine
        m.on_observation(payload)
        if m.busy:
            self.deadline = time.monotonic() + self.tel_deadline
            self.t_obs = t
        self.timing["compute_s"] += time.perf_counter() - t
        self.timing["steps"] += 1

    def on_tel(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        if self.ended:  # after End (and maybe the final report) a late neighbour's telemetry
            return  # must not complete a step: its action would go out with no ledger left
        m = self.machine
        was_busy = m.busy
        t = time.perf_counter()
        m.on_telemetry(payload)
        if was_busy and not m.busy:
            t2 = time.perf_counter()
            self.timing["compute_s"] += t2 - t
            self.timing["telemetry_wait_s"] += t - self.t_obs

    def on_tel_secure(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        if self.ended:  # as on_tel
            return
        sender = self.tel_senders.get(key)
        if sender is None:  # not a sender of this swarm (a wildcard subscription)
            self.rejects.reject(
                ProtocolError(
                    "Telemetry", "key", "no sender of this swarm", reason="unexpected", value=key
                )
            )
            return
        m = self.machine
        was_busy = m.busy
        t = time.perf_counter()
        m.on_telemetry(payload, sender)
        if was_busy and not m.busy:
            t2 = time.perf_counter()
            self.timing["compute_s"] += t2 - t
            self.timing["telemetry_wait_s"] += t - self.t_obs

    def tel_key(self, i: int) -> str:
        """The key this agent puts its telemetry for agent i on."""
        if self.secure_id is None:
            return self.keys.telemetry(i)
        return self.keys.telemetry_from(i, self.secure_id)

    def on_end(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        if self.rejects.safe_decode(payload, expect=End, source=key) is not None:
            self.ended = True

    def report(self) -> None:
        m = self.machine
        if m is None or self.final_sent:
            return
        self.final_sent = True
        rows, m.ledger.rows = m.ledger.rows or [], None
        through = max(self.reported_through, tuple(rows[-1][:2]) if rows else (-1, -1))
        data = encode_report(
            "final", m.agent_id, self.zid, self.report_seq, through, rows,
            ledger=m.ledger.to_dict(), counters=asdict(m.counters),
            rejected=self.rejects.total, timing=self.timing,
            rejected_by_cause={f"{k}/{r}": c for (k, r), c in self.rejects.counts().items()},
        )  # fmt: skip
        self.report_seq += 1
        self.bus.publish(self.report_key, data, attachment=self.att)

    def _check_stop(self) -> None:
        if self.stop_reason is not None:
            raise Stop(self.stop_reason)
        if self.hub_gone_at is not None and time.monotonic() - self.hub_gone_at > HUB_GRACE_S:
            raise Stop(StopReason.HUB_GONE)

    def loop(self) -> None:
        b, m = self.bus, self.machine
        cpu_main, cpu_all = time.thread_time(), time.process_time()
        while not self.ended:
            self._check_stop()
            if m.busy:
                b.pump(max(0.0, self.deadline - time.monotonic()))
                if m.busy and time.monotonic() >= self.deadline:
                    t = time.perf_counter()
                    self.timing["telemetry_wait_s"] += t - self.t_obs
                    m.on_deadline()
                    self.timing["compute_s"] += time.perf_counter() - t
            else:
                b.pump(0.25)
        # CPU of this process while it ran steps: the main thread (state machine, codec,
        # puts) and all threads (plus Zenoh's own: network, rx/tx, callback threads)
        self.timing["cpu_main_s"] = time.thread_time() - cpu_main
        self.timing["cpu_process_s"] = time.process_time() - cpu_all
        self.report()
        # Stay until the hub (which waits for every report) is gone, so the report is
        # delivered; never longer than a few seconds.
        t_end = time.monotonic() + 5.0
        while time.monotonic() < t_end and self.hub_gone_at is None and self.stop_reason is None:
            b.pump(0.05)


def _welcome_part(w: Welcome, key: str) -> Any:
    """One part of the Welcome's scenario mapping (tools/swarm/processes.welcome_mapping)."""
    if key not in w.scenario:
        raise ConfigError(key, None, "missing from the hub's Welcome; is the hub older?", "Welcome")
    return w.scenario[key]


def run_agent(args: argparse.Namespace) -> int:
    """The agent process until it leaves; never returns (`fast_exit`)."""
    import torch

    torch.set_num_threads(1)
    set_title("skycell agent")  # "skycell agent J" once the hub has given it its id
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(asctime)s agent %(levelname)s %(message)s",
    )
    creds = from_args(args)
    secure = creds is not None
    listen = args.listen
    if listen is None:
        listen = [default_endpoint("tcp/127.0.0.1:0", secure)] if args.mode == "peer" else []
    listen = [e for e in listen if e != "none"]
    connect = args.connect or [default_endpoint("tcp/127.0.0.1:7447", secure)]
    secure_id = None
    if creds is not None:
        secure_id = creds.agent_id
        if secure_id is None:
            raise CredentialError("--cert", str(creds.cert), "the hub's; an agent needs agent-J's")
        if args.want_id >= 0 and args.want_id != secure_id:  # compose's SKYCELL_AGENT_ID
            raise CredentialError(
                "--cert", str(creds.cert), f"agent-{secure_id}'s; this is agent {args.want_id}"
            )
    client = args.mode == "client"
    bus = open_member(
        "agent", creds, args.mode, listen, connect,
        n_agents=creds.agents if creds is not None else 0, prefix=args.prefix,
        lease_s=args.lease_s, router=client,
        # a client gives up on the router after --join-timeout (-1, for ever, would hang a
        # container whose hub is unreachable)
        connect_timeout_ms=int(args.join_timeout * 1000) if client else None,
        retry_s=args.join_timeout if client else 0.0,
    )  # fmt: skip
    agent = AgentProcess(bus, args, secure_id)

    def on_stop(reason: StopReason) -> None:
        agent.stop_reason = reason
        bus.wake()

    on_stop_signals(on_stop)
    rc = 0
    try:
        w = agent.join()
        agent.build(w)
        if args.health_file:
            Path(args.health_file).write_text(str(w.agent))
        agent.loop()
    except Stop as exc:
        rc = 0 if exc.reason.signalled else 4
        log.warning("agent stopping: %s", exc)
        if agent.machine is not None and exc.reason is not StopReason.HUB_GONE:
            agent.report()
            bus.publish(
                agent.join_key,
                encode(Leave(agent=agent.machine.agent_id, session=agent.zid)),
                attachment=agent.att,
            )
            time.sleep(0.05)  # let the last puts leave before the session closes
        if exc.reason is StopReason.HUB_GONE:
            print("skycell agent: the hub is gone; leaving", file=sys.stderr)
    except TimeoutError as exc:
        print(f"skycell agent: {exc}", file=sys.stderr)
        rc = 3
    finally:
        bus.close()
    fast_exit(rc)
    return rc
