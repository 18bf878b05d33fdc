"""`skycell up`: run a swarm and summarise it, over either transport.

The summary's keys are the same for both transports (tools/summary.py); the overhead figures
come from the agents' own ledgers of what they sent, merged, and sit beside the paper's bound
(U_L - 1) E for CMAD-DDQN or (U_G - 1) E for MADDPG, E being the measured telemetry size.
"""

from __future__ import annotations

import signal
import time
from pathlib import Path
from typing import Any

from skycell.hub.run_summary import run_figures
from skycell.tools.progress import progress_bar as tqdm  # a bar on a tty, lines in a log
from skycell.tools.scenario import Scenario


def shipped_checkpoint(scenario: Scenario, learn: bool = False, quiet: bool = False) -> str | None:
    """The shipped agents' folder where this run fits them (agent/shipped.py), else None;
    either way one line on stderr says what flies, so nobody mistakes untrained networks
    for trained ones."""
    import sys

    from skycell.agent import shipped
    from skycell.agent.methods import LEARNERS

    if scenario.method not in LEARNERS:
        return None
    found, why = shipped.find(
        scenario.method, scenario.to_dict(), scenario.world.model_fingerprint()
    )
    if found is not None and learn:  # shipped agents are flight checkpoints
        found, why = None, "--learn: the shipped agents fly but cannot learn (no optimiser state)"
    if not quiet:
        if found is not None:
            print(f"up: flying {found.describe()}; --untrained for fresh networks",
                  file=sys.stderr)  # fmt: skip
        else:
            print(f"up: {why}; flying untrained {scenario.method} networks "
                  "(skycell train, then --checkpoint DIR)", file=sys.stderr)  # fmt: skip
    return str(found.path) if found is not None else None


def replay_hint(log: str | Path) -> str:
    """The one command that shows a recording, spelt as this one was called (`make run`
    calls .venv/bin/skycell)."""
    import sys

    exe = sys.argv[0] if sys.argv and Path(sys.argv[0]).name == "skycell" else "skycell"
    return f"replay it: {exe} replay {log}   (or --save run.rrd, --web, --screenshot out.png)"


def run_up(
    scenario: Scenario,
    transport: str = "zenoh",
    checkpoint: str | None = None,
    learn: bool = False,
    progress: bool = True,
    log: str | None = None,
    allow_model_mismatch: bool = False,
    secure: bool = True,
) -> dict[str, Any]:
    """`secure` (Zenoh only): mutual TLS and access control with credentials made for this run
    (docs/ZENOH.md, "Security"); off, plain TCP as before, and a warning on stderr says so."""
    if transport != "local" and not secure:
        import sys

        from skycell.protocol.security import insecure_warning

        print(insecure_warning("up"), file=sys.stderr, flush=True)
    if log is not None and str(log) == "auto":  # resolved here, so the summary can name it
        log = str(default_log_path())
    if transport != "local":
        from skycell.tools.swarm.zenoh_swarm import run_zenoh

        out = run_zenoh(
            scenario,
            checkpoint=checkpoint,
            learn=learn,
            progress=progress,
            log=log,
            allow_model_mismatch=allow_model_mismatch,
            secure=secure,
        )
        if log is not None:
            out.setdefault("log", log)
        return out
    from skycell.tools.swarm.local_swarm import build_policies, run_local

    n = scenario.world.uavs.count
    policies = build_policies(scenario, n, learn)
    if checkpoint is not None:
        from skycell.agent.checkpoint import load_checkpoint

        policies = load_checkpoint(
            checkpoint,
            expect_method=scenario.method,
            n_agents=n,
            world_model=scenario.world.model_fingerprint(),
            allow_model_mismatch=allow_model_mismatch,
        ).policies(scenario.agent)
        for p in policies:
            p.learning = learn
    total = scenario.episodes * (scenario.world.steps + 1)
    bar = tqdm(
        total=total,
        desc=f"up local {scenario.method}",
        unit="step",
        disable=not progress,
        leave=False,
    )
    # SIGTERM/SIGINT end the run after the step in progress and keep its summary so far, as
    # the Zenoh hub does (tools/interrupted.py); the recorder then closes with that summary
    recorder = open_recorder(scenario, log, "local", signals=False)
    got: list[int] = []
    old = _catch_signals(got)
    try:
        run = run_local(
            scenario,
            policies=policies,
            on_step=lambda hub, info: bar.update(1),
            recorder=recorder,
            stop=lambda: bool(got),
        )
        bar.close()
        out = run_figures(
            run.hub.counters,
            run.ledger,
            run.wall_s,
            name=scenario.name,
            method=scenario.method,
            seed=scenario.seed,
            n_agents=scenario.world.uavs.count,
            max_neighbours=scenario.world.comms.max_neighbours,
            sends=policies[0].sends,
            missed_telemetry=sum(a.counters.missed_telemetry for a in run.agents),
            rejected=run.rejects.total,
            transport="local",
        )
        if got:
            out["interrupted"] = signal.Signals(got[0]).name
            if recorder is not None:
                recorder.stopped_by(got[0])
        if recorder is not None:
            out["log"] = str(recorder.path)
            recorder.close(out)
        if got:
            from skycell.tools.interrupted import Interrupted

            raise Interrupted(got[0], out)
        return out
    finally:
        _restore_signals(old)
        if recorder is not None:
            recorder.close()


def run_status(out: dict[str, Any]) -> int:
    """`skycell up`'s exit status for the run's summary `out`: 0, or the hub's
    FORGED_END_STATUS (5) with a loud line on stderr where an End the hub did not send stopped
    the run (only an --insecure swarm lets anyone send one; docs/ZENOH.md, "Security")."""
    import sys

    from skycell.hub.process import FORGED_END, FORGED_END_STATUS

    if out.get("interrupted") != FORGED_END:
        return 0
    print(
        f"skycell up: WARNING: an End its hub did not send stopped the run after "
        f"{out.get('steps', 0)} steps (security {out.get('security', 'off')!r}: anyone who "
        f"reaches the port can send one); the summary is marked interrupted: {FORGED_END!r}",
        file=sys.stderr,
    )
    return FORGED_END_STATUS


def _catch_signals(got: list[int]) -> dict[int, Any] | None:
    """SIGTERM and SIGINT append their number to `got` instead of ending the process (the
    loop polls it); None where handlers cannot be installed (not the main thread)."""
    old = {}
    try:
        for signum in (signal.SIGTERM, signal.SIGINT):
            old[signum] = signal.signal(signum, lambda n, _f: got.append(n))
    except ValueError:
        _restore_signals(old)
        return None
    return old


def _restore_signals(old: dict[int, Any] | None) -> None:
    for signum, handler in (old or {}).items():
        signal.signal(signum, handler)


def default_log_path(root: str | Path = "runs") -> Path:
    """runs/<UTC timestamp>/run.mcap (a suffix keeps two runs of one second apart)."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    folder = Path(root) / stamp
    n = 1
    while (folder / "run.mcap").exists():
        n += 1
        folder = Path(root) / f"{stamp}-{n}"
    return folder / "run.mcap"


def open_recorder(
    scenario: Scenario,
    log: str | Path | None,
    transport: str,
    signals: bool = True,
    security: str = "off",
):
    """The run's MCAP Recorder (hub/recording/), or None when `log` is None (--no-log).

    `log` "auto" records to default_log_path(). SIGTERM/SIGINT then close the file properly.
    Both transports' hubs open theirs here; `security` (the Zenoh hub's "mtls+acl" or "off")
    lets `skycell overhead` count the security bytes from the recording alone."""
    if log is None:
        return None
    from skycell.hub.recording import Recorder

    path = default_log_path() if str(log) == "auto" else Path(log)
    rec = Recorder(
        path,
        scenario.to_dict(),
        {"transport": transport, "scenario_source": scenario.source, "security": security},
        dt=scenario.world.dt,
    )
    if signals:  # a process with its own SIGTERM handling (the Zenoh hub) closes it itself
        rec.install_signal_handlers()
    return rec
