"""`skycell hub`: the hub as its own OS process on Zenoh (docs/ZENOH.md).

It owns the clock and the world (the same `Coordinator` as the in-process swarm), waits for
N agents to join, binds each id to the joining session's Zenoh id, runs the lockstep steps
with the deadlines of `SwarmConfig`, and never relays telemetry. At the end it tells the agents
(End), collects their end-of-run reports and builds the run's summary itself
(hub/run_summary.py: the same keys as the in-process swarm's, and its own). The telemetry it
never sees reaches it as the rows each agent reports having put (protocol/reports.py: in
batches during the run, the rest in the final report); the hub hands them to its recording's
/telemetry and builds the summary's overhead from the very same rows, so the two agree by
construction. A session whose final report never came (an agent killed) is an event,
`report_lost`.

Everything happens on the main thread: Zenoh callbacks only queue what arrived
(`protocol/zenoh_bus.py`), `ZenohBus.pump` hands it to the handlers here.

This module knows the world and the protocol only: no learner, no torch, no CLI. The
`skycell hub` front (tools/swarm/processes.py) parses the flags, loads and checks the scenario and
calls `run_hub` with the world's config, the swarm's timing and the scenario as the mapping the
agents are welcomed with, plus the hooks that need tools/ (summary, recording).
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from skycell.hub.bounds import bounds_of
from skycell.hub.config import WorldConfig
from skycell.hub.rebinds import EventBudget, RebindLimit
from skycell.hub.run_summary import run_summary
from skycell.protocol import keys as K
from skycell.protocol.bounds import WELCOME_KEY as BOUNDS_KEY
from skycell.protocol.codec import encode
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
from skycell.protocol.methods import canonical, sends
from skycell.protocol.rejects import RejectLog
from skycell.protocol.report_fence import ReportFence
from skycell.protocol.reports import (
    TelemetryTally,
    decode_report,
    report_max_bytes,
)
from skycell.protocol.security import (
    CredentialError,
    default_endpoint,
    from_args,
)
from skycell.protocol.swarm import SwarmConfig
from skycell.protocol.zenoh_bus import ZenohBus

log = logging.getLogger("skycell.hub")

SETTLE_S = 0.2  # after the last agent is ready, before step 0: declarations settle
REPORT_TIMEOUT_S = 5.0
STOP_REPORT_TIMEOUT_S = 1.0  # stopped early (a signal): what the agents still report
PROGRESS_EVERY_S = 0.2
MAX_FLAGS = 64  # report_invalid events kept (one per session and field); the rest are counted
FORGED_END = StopReason.FORGED_END.value  # the summary's `interrupted` then (--insecure)
FORGED_END_STATUS = 5  # the hub's exit status then
# the hub's exit status by why it stopped early (1: any other)
STOP_STATUS = {
    StopReason.SIGTERM: 143,
    StopReason.SIGINT: 130,
    StopReason.FORGED_END: FORGED_END_STATUS,
}


class HubProcess:
    """The hub's main loop around a `Coordinator`; `bus` is an open `ZenohBus`.

    `scenario` is the mapping every agent is welcomed with (the run's method, seed and episodes,
    the agents' config, the swarm's timing); the hub adds its world model's fingerprint under
    "world_model", so an agent checks a checkpoint against it without knowing the world, and
    the run's plausibility bounds under "bounds" (hub/bounds.py), which agents hold telemetry
    and observations against."""

    def __init__(
        self,
        world: WorldConfig,
        swarm: SwarmConfig,
        scenario: dict[str, Any],
        bus: ZenohBus,
        *,
        trajectory: bool = False,
        barrier: str | None = None,
        recorder: Any = None,
        progress: bool = False,
        parent_pid: int | None = None,
        pace_s: float = 0.0,
        secure: bool = False,
    ):
        from skycell.hub.coordinator import Coordinator
        from skycell.hub.world import World

        self.world_cfg = world
        self.method = scenario["method"]
        self.seed = scenario["seed"]
        self.scenario_name = scenario["name"]
        self.bus = bus
        self.n = world.uavs.count
        self.swarm = swarm
        self.prefix = swarm.key_prefix
        self.keys = K.Keys(self.prefix)
        self._end_key = self.keys.end()
        self.sends = sends(self.method)
        self.rejects = RejectLog()
        self.barrier = Path(barrier) if barrier else None
        self.recorder = recorder
        self.progress = progress
        self.parent_pid = parent_pid
        self.want_trajectory = trajectory
        self.episode_starts: list[float] = []
        self.pace_s = pace_s
        # secure (protocol/security.py): every agent joins on its own key, which only its
        # certificate may put on, and gets the id its certificate names
        self.secure = secure
        self.trajectory: list[tuple[int, int, list]] = []
        self.bound: dict[int, str] = {}  # agent id -> Zenoh session id that joined with it
        self.live: set[int] = set()  # ids whose liveliness token is alive
        self.reports: dict[str, dict] = {}  # session -> its end-of-run report
        self.tally = TelemetryTally(self.n)  # the telemetry rows the agents reported
        # what the hub published, to hold the members' reports against (docs/ZENOH.md)
        self.fence = ReportFence(self.n, self.prefix, self.sends)
        self.reports_flagged: list[dict] = []  # report_invalid events: figures left out
        self._flagged: set[tuple[str, str]] = set()
        self.ended = False  # this hub has sent End
        self.forged_ends = 0  # Ends it did not send (an insecure swarm's outsiders)
        self.report_max = report_max_bytes(self.n, scenario["episodes"], world.steps)
        self.sessions: dict[str, int] = {}  # every session ever bound -> its agent id
        self.reports_lost: list[dict] = []
        self.collected = False
        self.events: list[dict] = []
        self.joins = 0
        self.refused_joins = 0
        self.rebinds = RebindLimit()  # binds of one id to new sessions, rate-limited
        self.event_budget = EventBudget()  # join / report_lost events kept per id
        self.impostors = 0
        self.stop_reason: StopReason | None = None
        self.bounds = bounds_of(world, scenario["episodes"])
        self._scenario_dict = {
            **scenario,
            "world_model": world.model_fingerprint(),
            BOUNDS_KEY: self.bounds.to_dict(),  # what an agent holds messages' values against
        }
        self._welcomed: dict[str, Welcome] = {}
        self._last_progress = 0.0
        self._steps_done = 0
        episodes = scenario["episodes"]
        self.total_steps = episodes * (world.steps + 1)
        self.t_start = 0.0
        self.wall_s = 0.0
        self.timing = {"world_s": 0.0, "fanout_s": 0.0, "put_s": 0.0, "wait_s": 0.0}
        self.coord = Coordinator(
            World(world, seeds=[self.seed]), episodes, self._send,
            "global" if self.sends == "all" else "anr",
            prefix=self.prefix, rejects=self.rejects, on_step=self._on_step, bounds=self.bounds,
        )  # fmt: skip
        if recorder is not None:
            self.coord.on_step = self._on_step_rec

    # ---- transport glue -----------------------------------------------------------------
    def _send(self, key: str, payload: bytes) -> None:
        if key == self._end_key:
            self.ended = True  # before the put: Zenoh hands a session its own puts too
        self.bus.publish(key, payload)
        if self.recorder is not None:
            self.recorder.message(key, payload)

    def _event(self, kind: str, **fields: Any) -> None:
        # the step beside the wall clock: how long something lasted in steps is what a test or
        # a reader of the summary can hold the hub's counters to (absent_actions)
        ev = {"t": time.time(), "step": self._steps_done, "event": kind, **fields}
        self.events.append(ev)
        log.info("%s %s", kind, fields)
        if self.recorder is not None:
            self.recorder.event(kind, **fields)

    def _on_step(self, coord: Any, info: Any) -> None:
        self._steps_done += 1
        self.fence.on_step(coord.episode, int(info.step), coord.observations())
        if int(info.step) == 0:
            self.episode_starts.append(time.perf_counter())
        if self.want_trajectory:
            self.trajectory.append((coord.episode, int(info.step), info.pos[0].tolist()))
        if self.progress:
            now = time.monotonic()
            if now - self._last_progress >= PROGRESS_EVERY_S:
                self._last_progress = now
                self._print_progress()

    def _on_step_rec(self, coord: Any, info: Any) -> None:
        self._on_step(coord, info)
        self.recorder.on_step(coord, info)

    def _print_progress(self) -> None:
        print(f"@progress {self.coord.episode} {self._steps_done} {self.total_steps}", flush=True)

    def setup(self) -> None:
        b, k = self.bus, self.keys
        b.subscribe_sample(k.all_joins() if self.secure else k.join(), self.on_join)
        b.subscribe_sample(k.all_actions(), self.on_action)
        b.subscribe_sample(k.all_reports(), self.on_report)
        b.watch_liveliness(k.all_live(), self.on_live)
        for j in range(self.n):
            b.publisher(k.obs(j))
        b.publisher(k.end())
        if not self.secure:  # anyone may put an End here: the hub watches for one not its own
            b.subscribe_sample(k.end(), self.on_end)
        b.declare_token(k.hub_live())

    def on_end(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        """An End on the swarm's End key. The hub's own comes after `ended` is set; any other
        is forged (only an insecure swarm lets anyone put one): the agents that got it have
        left, so the run stops here, marked (docs/ZENOH.md, "Security")."""
        if self.ended:
            return
        self.forged_ends += 1
        sender = attachment.decode("ascii", "replace") if attachment else None
        if self.forged_ends == 1:
            self._event("forged_end", attachment=sender, bytes=len(payload))
            log.error("an End the hub did not send arrived (--insecure): stopping the run")
        self.stop_reason = StopReason.FORGED_END

    # ---- membership ---------------------------------------------------------------------
    def on_join(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        msg = self.rejects.safe_decode(payload, expect=(Join, Leave), source=key)
        if msg is None:
            return
        sender = attachment.decode("ascii", "replace") if attachment else None
        if self.secure:  # the key is the certificate's id (access control); so must the payload
            j_key = self.keys.agent_of(key, "j")
            claimed = msg.agent if isinstance(msg, Leave) else msg.wanted
            if j_key is None or claimed != j_key:
                self._impostor("Leave" if isinstance(msg, Leave) else "Join", claimed, sender)
                return
        if isinstance(msg, Leave):
            if self.bound.get(msg.agent) != sender or msg.session != sender:
                self._impostor("Leave", msg.agent, sender)
                return
            self._event("leave", agent=msg.agent, session=sender)
            self.coord.mark_absent(msg.agent)
            return
        if msg.session != sender:
            self._impostor("Join", msg.wanted, sender)
            return
        if msg.method != "any" and canonical(msg.method) != canonical(self.method):
            self.refused_joins += 1
            log.warning("join from %s runs %s, this swarm runs %s", sender, msg.method, self.method)
            return
        old = self._welcomed.get(msg.session)
        if old is not None:  # a repeated Join: the same answer again
            self.bus.publish(self._welcome_key(old), encode(old))
            return
        j = self._assign(msg)
        if j is None:
            self.refused_joins += 1
            log.warning("join from %s refused: no free id (all %d taken)", sender, self.n)
            return
        if not self.rebinds.allow(j):  # one certificate's holder binding j again and again
            self.refused_joins += 1
            detail = f"agent {j} bound to new sessions too often (hub/rebinds.py)"
            err = ProtocolError("Join", "session", detail, reason="rebind_rate", value=sender)
            self.rejects.reject(err, source=key)
            return
        previous = self.bound.get(j)
        if previous is not None:
            self._welcomed.pop(previous, None)
        self.bound[j] = msg.session
        self.sessions[msg.session] = j
        self.joins += 1
        w = Welcome(
            session=msg.session,
            agent=j,
            n_agents=self.n,
            seed=self.seed,
            method=self.method,
            scenario=self._scenario_dict,
        )
        self._welcomed[msg.session] = w
        self.fence.joined(msg.session, j)
        if self.event_budget.take("join", j):
            self._event("join", agent=j, session=msg.session, rejoin=previous is not None)
        self.bus.publish(self._welcome_key(w), encode(w))

    def _welcome_key(self, w: Welcome) -> str:
        """The joiner's Welcome key: its session's, or in a secure swarm its id's (which only
        its certificate may subscribe to)."""
        return self.keys.welcome(str(w.agent) if self.secure else w.session)

    def _assign(self, msg: Join) -> int | None:
        """The wanted id if it is free or its holder is gone, else the lowest free id."""
        w = msg.wanted
        if 0 <= w < self.n and (w not in self.bound or w not in self.live):
            return w
        if self.secure:  # a certificate's id or none
            return None
        for j in range(self.n):
            if j not in self.bound:
                return j
        return None

    def on_live(self, key: str, alive: bool) -> None:
        j = self.keys.agent_of(key, "l")
        if j is None or j >= self.n:
            return
        if alive:
            if j not in self.live:
                self.live.add(j)
                self.coord.mark_present(j)
                self._event("ready", agent=j)
        elif j in self.live:
            self.live.discard(j)
            self.coord.mark_absent(j)
            self._event("gone", agent=j)

    def _impostor(self, kind: str, agent: int, sender: str | None) -> None:
        self.impostors += 1
        self.rejects.reject(
            ProtocolError(
                kind,
                "session",
                f"agent {agent} claimed by session {sender!r}, bound to {self.bound.get(agent)!r}",
                reason="impostor",
                value=sender,
            )
        )

    def on_action(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        j = self.keys.agent_of(key, "a")
        sender = attachment.decode("ascii", "replace") if attachment else None
        if j is None or self.bound.get(j) != sender:
            self.coord.counters.impostor_actions += 1
            self._impostor("Action", -1 if j is None else j, sender)
            return
        if self.recorder is not None:
            self.recorder.message(key, payload)
        self.coord.on_action(key, payload)

    def on_report(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        """A batch of telemetry rows or an end-of-run report: checked, its rows handed to the
        recording (one list extend) and tallied; a final report is kept for the summary."""
        j = self.keys.agent_of(key, "x")
        sender = attachment.decode("ascii", "replace") if attachment else None
        if j is None or sender is None or sender not in self._sessions_of(j):
            self._impostor("Report", -1 if j is None else j, sender)  # before reading a byte
            return
        try:
            rep = decode_report(payload, j, self.n, self.report_max)
        except ProtocolError as exc:  # a type: the whole report refused
            self.rejects.reject(exc, source=key)
            self._flag(j, sender, exc, "the whole report")
            return
        bad = self.fence.check_rows(sender, rep)  # against what the hub published
        if bad is not None:  # refused whole: none of its rows recorded or summed
            self.rejects.reject(bad, source=key)
            self._flag(j, sender, bad, "its rows")
            rep["rows"], rep["through"] = rep["rows"][:0], (-1, -1)
        if self.recorder is not None and len(rep["rows"]):
            self.recorder.telemetry_block(rep["rows"])
        for ev in self.tally.add(sender, rep):
            self._event(ev.pop("kind"), **ev)
        if rep["kind"] == "final":
            rep["figures"], problems = self.fence.check_final(sender, rep)
            for p in problems:  # each left out of the totals alone
                self._flag(j, sender, p, "this figure")
            if problems:
                self.rejects.reject(problems[0], source=key)
            self.reports[sender] = rep

    def _flag(self, j: int, session: str, err: ProtocolError, left_out: str) -> None:
        """A report_invalid event (once per session and field, at most MAX_FLAGS): the
        session's share of the run's figures is incomplete."""
        if (session, err.field) in self._flagged or len(self.reports_flagged) >= MAX_FLAGS:
            return
        self._flagged.add((session, err.field))
        ev = {"agent": j, "session": session, "field": err.field, "reason": err.reason,
              "detail": err.detail[:300], "left_out": left_out}  # fmt: skip
        self.reports_flagged.append(ev)
        self._event("report_invalid", **ev)

    def _sessions_of(self, j: int) -> set[str]:
        return {s for s, w in self._welcomed.items() if w.agent == j}

    # ---- the run ------------------------------------------------------------------------
    def _check_stop(self) -> None:
        if self.stop_reason is not None:
            raise Stop(self.stop_reason)
        if self.parent_pid is not None and os.getppid() != self.parent_pid:
            raise Stop(StopReason.PARENT_GONE)

    def wait_for_agents(self) -> None:
        t_end = time.monotonic() + self.swarm.join_timeout_s
        last_log = 0.0
        while not (len(self.live) >= self.n and all(j in self.bound for j in self.live)):
            self._check_stop()
            if time.monotonic() > t_end:
                raise TimeoutError(
                    f"only {len(self.live)} of {self.n} agents joined within "
                    f"{self.swarm.join_timeout_s} s"
                )
            self.bus.pump(0.05)
            if time.monotonic() - last_log > 5:
                last_log = time.monotonic()
                log.info("waiting for agents: %d of %d ready", len(self.live), self.n)
        t_settle = time.monotonic() + SETTLE_S
        while time.monotonic() < t_settle:
            self.bus.pump(0.02)
        if self.barrier is not None:
            self._barrier("ready", "go")

    def _barrier(self, mine: str, theirs: str) -> None:
        """Test hook: write `mine`, then wait (pumping) until `theirs` exists."""
        (self.barrier / mine).write_text(json.dumps({"pid": os.getpid()}))
        while not (self.barrier / theirs).exists():
            self._check_stop()
            self.bus.pump(0.01)

    def run_steps(self) -> None:
        coord, bus = self.coord, self.bus
        deadline_s = self.swarm.action_deadline_s
        mono = time.monotonic
        perf = time.perf_counter
        tm = self.timing
        cpu_main, cpu_all = time.thread_time(), time.process_time()
        self.t_start = perf()
        t = perf()
        coord.start_episode()
        tm["fanout_s"] += perf() - t
        t_next = mono() + self.pace_s
        # advance = world step + fan-out (observations built, encoded, put); the coordinator
        # times the fan-out and the puts within it (Coordinator.publish_s, send_s)
        while not coord.finished:
            self._check_stop()
            if self.pace_s > 0:  # at most one step per pace_s (demos, fault tests)
                while mono() < t_next:
                    bus.pump(max(0.0, t_next - mono()))
                t_next = mono() + self.pace_s
            t = perf()
            deadline = mono() + deadline_s
            while not coord.ready:
                remaining = deadline - mono()
                if remaining <= 0:
                    break
                bus.pump(remaining)
            if not coord.ready:
                coord.on_deadline()
            t2 = perf()
            tm["wait_s"] += t2 - t
            if coord.info is not None and coord.info.step >= coord.steps:
                coord.advance()  # end of episode: reset + publish (or End)
                tm["fanout_s"] += perf() - t2
                continue
            publish_s, send_s = coord.publish_s, coord.send_s
            coord.advance()
            dt = perf() - t2
            fan = coord.publish_s - publish_s
            tm["fanout_s"] += fan
            tm["put_s"] += coord.send_s - send_s
            tm["world_s"] += dt - fan
        self.wall_s = perf() - self.t_start
        tm["cpu_main_s"] = time.thread_time() - cpu_main
        tm["cpu_process_s"] = time.process_time() - cpu_all
        if self.progress:
            self._print_progress()

    def collect_reports(self, timeout_s: float = REPORT_TIMEOUT_S) -> None:
        """Waits up to `timeout_s` for the final reports of the agents still alive, then
        records a `report_lost` event for every session ever bound whose final report never
        came (killed, or frozen past the wait): its telemetry after `reported_through` is
        missing from the recording and the summary, and they say so."""
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            want = {self.bound[j] for j in self.live if j in self.bound}
            if want <= set(self.reports):
                break
            self.bus.pump(0.05)
        else:
            log.warning(
                "reports missing from agents %s",
                sorted(j for j in self.live if self.bound.get(j) not in self.reports),
            )
        self.collected = True
        for ev in self.tally.missing(self.sessions):
            ev.pop("kind")
            if self.event_budget.take("report_lost", ev["agent"]):
                self.reports_lost.append(ev)
                self._event("report_lost", **ev)

    def summary(self) -> dict[str, Any]:
        """The run's summary: the in-process swarm's keys and the Zenoh hub's own
        (hub/run_summary.py)."""
        return run_summary(self)

    def finish(self, reason: str = "done") -> None:
        self._send(self.keys.end(), encode(End(reason=reason)))


# ---- the process --------------------------------------------------------------------------
def run_hub(
    world: WorldConfig,
    swarm: SwarmConfig,
    scenario: dict[str, Any],
    args: Any,
    *,
    open_recorder: Callable[[], Any] | None = None,
    write_summary: Callable[[dict[str, Any]], None] | None = None,
    format_summary: Callable[[dict[str, Any]], str] | None = None,
) -> int:
    """The hub process until the run ends; never returns (`fast_exit`).

    `args` carries the `skycell hub` flags (tools/swarm/processes.py): Zenoh's mode, listen and
    connect, the test hooks (trajectory, barrier, ready_file, pace), progress, quiet, verbose
    and exit_with_parent. `open_recorder()` opens the MCAP recording (None: no recording),
    `write_summary(out)` writes --summary-json before the recording is closed with it;
    `format_summary(out)`, the table `skycell up` prints, ends the log of a run that ended."""
    set_title("skycell hub")
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s hub %(levelname)s %(message)s",
    )
    creds = from_args(args)
    secure = creds is not None
    if creds is not None and creds.agent_id is not None:
        raise CredentialError("--cert", str(creds.cert), f"{creds.name}'s; the hub needs hub's")
    listen = args.listen or [default_endpoint("tcp/127.0.0.1:7447", secure)]
    bus = open_member(
        "hub", creds, args.mode, listen, args.connect or [], n_agents=world.uavs.count,
        prefix=swarm.key_prefix, lease_s=swarm.lease_s, router=args.mode == "router",
        # what Zenoh reassembles at most: the largest report of this run (docs/ZENOH.md, Limits)
        max_message_bytes=report_max_bytes(world.uavs.count, scenario["episodes"], world.steps),
    )  # fmt: skip
    recorder = None
    hub: HubProcess | None = None
    rc = 0
    stopped = ""  # why the run stopped early (StopReason's value)

    def on_stop(reason: StopReason) -> None:
        if hub is not None:
            hub.stop_reason = reason
        bus.wake()

    on_stop_signals(on_stop)
    try:
        recorder = open_recorder() if open_recorder is not None else None
        hub = HubProcess(
            world,
            swarm,
            scenario,
            bus,
            trajectory=bool(args.trajectory),
            barrier=args.barrier,
            recorder=recorder,
            progress=args.progress,
            parent_pid=os.getppid() if args.exit_with_parent else None,
            pace_s=args.pace,
            secure=secure,
        )
        hub.setup()
        if args.ready_file:
            Path(args.ready_file).write_text(bus.zid)
        hub.wait_for_agents()
        hub.run_steps()
        if hub.barrier is not None:
            hub._barrier("done", "end")
        hub.collect_reports()
        out = hub.summary()
        if args.trajectory:
            np.save(args.trajectory, np.asarray([p for _e, _s, p in hub.trajectory]))
        if write_summary is not None:
            write_summary(out)
        if recorder is not None:
            recorder.close(out)
        if not args.progress and not args.quiet:
            print(
                json.dumps(
                    {
                        k: out[k]
                        for k in (
                            "steps",
                            "steps_per_second",
                            "agents",
                            "missed_actions",
                            "missed_telemetry",
                        )
                    }
                )
            )
            if format_summary is not None:
                print(format_summary(out), flush=True)
    except Stop as exc:
        log.warning("hub stopping: %s", exc)
        rc = STOP_STATUS.get(exc.reason, 1)
        stopped = exc.reason.value
        if exc.reason is StopReason.FORGED_END:
            print("skycell hub: stopped: an End this hub did not send arrived (--insecure: "
                  "anyone who reaches the port can send one); the summary is marked "
                  f"interrupted: {FORGED_END!r}", file=sys.stderr)  # fmt: skip
    except TimeoutError as exc:
        print(f"skycell hub: {exc}", file=sys.stderr)
        rc = 3
    finally:
        if hub is not None and not hub.coord.finished:
            try:
                hub.finish("stopped")  # agents leave now, not only once the token goes
                if (recorder is not None or stopped) and not hub.collected:
                    hub.collect_reports(STOP_REPORT_TIMEOUT_S)  # their last rows, or events
                if stopped and hub.t_start:  # the summary so far, marked (docs/ZENOH.md)
                    hub.wall_s = hub.wall_s or time.perf_counter() - hub.t_start
                    out = {**hub.summary(), "interrupted": stopped}
                    if write_summary is not None:
                        write_summary(out)
                    if recorder is not None:
                        recorder.close(out)
            except Exception:  # noqa: BLE001
                log.warning("no summary of the stopped run", exc_info=True)
        if recorder is not None and not recorder.closed:
            recorder.close()
        bus.close()
    fast_exit(rc)
    return rc
