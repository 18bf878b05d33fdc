"""The agent's side of the lockstep step, as a state machine driven by messages.

Phases 2 and 3 of the step (docs/ZENOH.md, "The step and its deadlines"): on an observation the
agent sends its telemetry to its audience, waits for its neighbours' telemetry (until every expected
sender has spoken or the transport calls `on_deadline`), then lets the policy act and replies to the
hub. No blocking calls and no threads: the in-process bus drives it by delivering messages, the
Zenoh process by feeding it from its subscriber queue. Either way the same bytes arrive in the same
roles.

What arrives is not trusted to be bounded (docs/ZENOH.md, "Limits"): each (episode, step)
observation is answered once (a repeated or older one is refused), telemetry ahead of the current
step is kept only for the next `EARLY_STEPS` steps and one message per sender and step, and with
the run's `Bounds` (from the Welcome) values no UAV of this run could report are refused. Every
refusal goes through the `RejectLog`, counted by cause.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from skycell.agent.policy import Policy
from skycell.protocol import keys
from skycell.protocol.accounting import Ledger
from skycell.protocol.bounds import Bounds
from skycell.protocol.codec import encode
from skycell.protocol.errors import ProtocolError
from skycell.protocol.messages import Action, Observation, Telemetry
from skycell.protocol.rejects import RejectLog

Send = Callable[[str, bytes], None]
Step = tuple[int, int]  # (episode, step)

# Telemetry for steps ahead of this agent's observation is kept for this many steps only. In
# lockstep a neighbour is at most one step ahead (it got the next observation first); two
# leaves room for a deadline, and bounds the buffer to 2 x (n - 1) messages.
EARLY_STEPS = 2


def _refusal(kind: str, field: str, detail: str, reason: str, value: object) -> ProtocolError:
    return ProtocolError(kind, field, detail, reason=reason, value=value)


@dataclass
class AgentCounters:
    """What went wrong on this agent's side, for the summary and the log."""

    missed_telemetry: int = 0
    late_telemetry: int = 0
    unexpected_telemetry: int = 0
    steps: int = 0


class AgentMachine:
    """Runs one policy for one agent id; `send(key, payload)` is its transport."""

    def __init__(
        self,
        policy: Policy,
        send: Send,
        n_agents: int,
        prefix: str = "sc",
        ledger: Ledger | None = None,
        rejects: RejectLog | None = None,
        bounds: Bounds | None = None,
    ):
        self.policy = policy
        self.bounds = bounds
        self.agent_id = policy.agent_id
        self.send = send
        self.prefix = prefix
        self.known = range(n_agents)
        self.ledger = ledger if ledger is not None else Ledger()
        self.rejects = rejects if rejects is not None else RejectLog()
        self.counters = AgentCounters()
        self.obs: Observation | None = None
        self.inbox: dict[int, Telemetry] = {}
        self.waiting: set[int] = set()
        self._early: dict[Step, dict[int, Telemetry]] = {}
        self._answered: Step | None = None  # the last observation's (episode, step)
        self._action_key = keys.action(self.agent_id, prefix)
        self._tel_keys: dict[int, str] = {}  # receiver -> its telemetry key
        # two-phase acting (in-process grouped training): when the step's telemetry is in, the
        # policy only prepares; the transport calls `complete()` once every agent has, after
        # the learners' stacked update (tools/swarm/local_swarm.py)
        self.two_phase = False
        self.prepared: Observation | None = None

    @property
    def busy(self) -> bool:
        """True while it waits for neighbours' telemetry of the current step."""
        return self.obs is not None and bool(self.waiting)

    def on_observation(self, payload: bytes) -> None:
        obs = self.rejects.safe_decode(payload, expect=Observation, known_agents=self.known)
        if obs is None:
            return
        if obs.agent != self.agent_id:
            self.rejects.reject(
                ProtocolError(
                    "Observation",
                    "agent",
                    f"for agent {obs.agent}, not mine",
                    reason="unexpected",
                    value=obs.agent,
                )
            )
            return
        here = (obs.episode, obs.step)
        last = self._answered
        if last is not None and here <= last:  # answered once: a flood of copies costs nothing
            self.rejects.reject(
                _refusal("Observation", "step", f"(episode, step) {here} after {last}: "
                         "each step's observation is answered once", "repeated", here)
            )  # fmt: skip
            return
        if self.bounds is not None and not self._plausible(self.bounds.check_observation, obs):
            return
        self._answered = here
        if self.busy:  # a new step began before the old one closed: close it as late
            self.on_deadline()
        self.obs = obs
        self.counters.steps += 1
        tel = self.policy.telemetry(obs) if obs.alive else None
        if tel is not None and obs.audience:
            data = encode(tel)
            n = len(data)
            send, record, tel_keys = self.send, self.ledger.record, self._tel_keys
            episode, step, me = obs.episode, obs.step, self.agent_id
            for k in obs.audience:
                key = tel_keys.get(k)
                if key is None:
                    key = tel_keys[k] = keys.telemetry(k, self.prefix)
                send(key, data)
                record(episode, step, me, k, n, key)
        expect = obs.neighbours if (self.policy.sends != "none" and obs.alive) else ()
        self.inbox = self._early.pop((obs.episode, obs.step), {})
        self._early = {k: v for k, v in self._early.items() if k > (obs.episode, obs.step)}
        self.inbox = {s: t for s, t in self.inbox.items() if s in expect}
        self.waiting = set(expect) - set(self.inbox)
        if not self.waiting:
            self._finish()

    def on_telemetry(self, payload: bytes, sender: int | None = None) -> None:
        """`sender`: who the transport vouches sent it (a secure swarm's key, which only the
        sender's certificate may put on; protocol/security.py); the payload must agree."""
        tel = self.rejects.safe_decode(payload, expect=Telemetry, known_agents=self.known)
        if tel is None:
            return
        if sender is not None and tel.sender != sender:
            self.rejects.reject(
                _refusal("Telemetry", "sender", f"{tel.sender} in a message from agent {sender}",
                         "impostor", tel.sender)
            )  # fmt: skip
            return
        if tel.sender == self.agent_id:
            self.rejects.reject(
                _refusal("Telemetry", "sender", "is this agent itself", "unexpected", tel.sender)
            )
            return
        if self.bounds is not None and not self._plausible(self.bounds.check_telemetry, tel):
            return
        obs = self.obs
        here = (tel.episode, tel.step)
        now = (obs.episode, obs.step) if obs is not None else (-1, -1)
        if here > now:  # a neighbour is ahead of our observation: keep it for that step
            self._keep_early(here, tel)
            return
        if here < now or tel.sender not in self.waiting:
            if here == now and obs is not None and tel.sender not in obs.neighbours:
                self.counters.unexpected_telemetry += 1
            else:
                self.counters.late_telemetry += 1
            return
        self.inbox[tel.sender] = tel
        self.waiting.discard(tel.sender)
        if not self.waiting:
            self._finish()

    def _plausible(self, check: Callable[[Any], None], msg: Any) -> bool:
        """`check(msg)` passed; else its refusal is counted and False."""
        try:
            check(msg)
        except ProtocolError as err:
            self.rejects.reject(err)
            return False
        return True

    def _ahead(self, here: Step) -> bool:
        """Whether `here` is one of the next EARLY_STEPS steps after the last observation (the
        next episode's first ones too); before any observation every step is."""
        last = self._answered
        if last is None:
            return True
        e, s = last
        return (here[0] == e and s < here[1] <= s + EARLY_STEPS) or (
            here[0] == e + 1 and here[1] < EARLY_STEPS
        )

    def _keep_early(self, here: Step, tel: Telemetry) -> None:
        """Keeps a neighbour's telemetry for a step this agent has not seen yet: at most
        EARLY_STEPS steps, one message per sender and step; the rest is refused and counted."""
        last = self._answered
        if last is not None and here <= last:  # a step already answered (after an episode's end)
            return  # as late as telemetry can be, and never read: dropped
        slot = self._early.get(here)
        if slot is None:
            if not self._ahead(here) or len(self._early) >= EARLY_STEPS:
                self.rejects.reject(
                    _refusal("Telemetry", "step", f"(episode, step) {here} is beyond the next "
                             f"{EARLY_STEPS} steps after {last}", "window", here)
                )  # fmt: skip
                return
            slot = self._early[here] = {}
        elif tel.sender in slot:
            self.rejects.reject(
                _refusal("Telemetry", "sender", f"{tel.sender} already sent step {here}",
                         "repeated", tel.sender)
            )  # fmt: skip
            return
        slot[tel.sender] = tel

    def on_deadline(self) -> None:
        """The transport's clock ran out for this step: pad the missing neighbours, go on."""
        if not self.busy:
            return
        self.counters.missed_telemetry += len(self.waiting)
        self.waiting = set()
        self._finish()

    def complete(self) -> None:
        """Second phase of a two-phase step: act on the prepared observation and reply."""
        obs, self.prepared = self.prepared, None
        if obs is not None:
            self.send(self._action_key, encode(self.policy.act_prepared(obs)))

    def _finish(self) -> None:
        obs = self.obs
        assert obs is not None
        if obs.done:
            self.policy.end_episode(obs, self.inbox)
            action = Action(agent=self.agent_id, episode=obs.episode, step=obs.step, index=6)
        elif self.two_phase:
            self.policy.prepare(obs, self.inbox)
            self.prepared = obs
            return
        else:
            action = self.policy.act(obs, self.inbox)
        self.send(self._action_key, encode(action))
        self.obs = None if obs.done else obs
        if obs.done:
            self.waiting = set()
