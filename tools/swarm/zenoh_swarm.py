"""`skycell up` over Zenoh: one hub process and N agent processes on loopback.

No external service: the hub is a Python Zenoh session listening on a free loopback port, each
agent a peer that connects to it and listens on its own ephemeral port (so agent-to-agent
telemetry takes direct links). Secure by default: `Swarm` makes throw-away credentials in its
folder (tools/swarm/credentials.py; `DIR/credentials`), every endpoint is tls/, and each process
gets its own certificate (the hub's; agent J's for the J-th agent spawned or `--want-id J`).
`Swarm` starts and stops the processes; `run_zenoh` is what `skycell up --transport zenoh`
calls.

No process is left behind: the hub leads a new process group and every agent joins it; on the
way out (normal end, Ctrl-C, SIGTERM, an exception, interpreter exit via atexit) the group gets
SIGTERM, then SIGKILL after a grace period. The hub also stops when its parent is gone, and the
agents when the hub's liveliness token is gone, so even a SIGKILLed `skycell up` leaves nothing
running for more than a few seconds.
"""

from __future__ import annotations

import atexit
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

# Swarm(checkpoint=AGENTS_CHOOSE): no --checkpoint and no --untrained for the agents, which then
# choose for themselves as a standalone `skycell agent` does (agent/shipped.py)
AGENTS_CHOOSE = "<the agents choose>"

GRACE_S = 3.0


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def skycell_cmd() -> list[str]:
    return [sys.executable, "-m", "skycell.tools.cli"]


class Child:
    """An agent forked by the fork server: the part of `Popen` the swarm uses, by pid (the
    fork server's kernel reaps it, so "gone" is "no such process")."""

    def __init__(self, pid: int):
        self.pid = pid
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            try:
                os.kill(self.pid, 0)
            except ProcessLookupError:
                self.returncode = 0
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        t_end = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if t_end is not None and time.monotonic() > t_end:
                raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout or 0)
            time.sleep(0.02)
        return 0

    def send_signal(self, sig: int) -> None:
        try:
            os.kill(self.pid, sig)
        except ProcessLookupError:
            pass

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class Swarm:
    """A hub and N agents as OS processes (tests drive faults through it)."""

    def __init__(
        self,
        scenario: Any,
        *,
        workdir: str | Path | None = None,
        mode: str = "peer",
        learn: bool = False,
        checkpoint: str | None = None,
        log: str | None = None,
        hub_args: Sequence[str] = (),
        agent_args: Sequence[str] = (),
        progress: bool = False,
        verbose: bool = False,
        fork: bool = True,
        secure: bool = True,
    ):
        self.scenario = scenario
        self.n = scenario.world.uavs.count
        self._own_dir = workdir is None
        self.dir = Path(workdir or tempfile.mkdtemp(prefix="skycell-up-"))
        self.dir.mkdir(parents=True, exist_ok=True)
        self.mode = mode
        self.port = free_port()
        # secure (the default): throw-away credentials for this run (tools/swarm/credentials.py),
        # tls/ endpoints, each process with its own certificate (hub, agent-J)
        self.secure = secure
        self.credentials: Path | None = None
        if secure:
            from skycell.tools.swarm.credentials import init

            self.credentials = init(self.dir / "credentials", self.n, days=1, overwrite=True)
        self.endpoint = f"{'tls' if secure else 'tcp'}/127.0.0.1:{self.port}"
        self.learn = learn
        self.checkpoint = checkpoint
        self.log = log
        self.hub_args = list(hub_args)
        self.agent_args = list(agent_args)
        self.progress = progress
        self.verbose = verbose
        self.fork = fork
        self.forkserver: subprocess.Popen | None = None
        self.hub: subprocess.Popen | None = None
        self.agents: list[Any] = []
        self.pgid: int | None = None
        self.summary_path = self.dir / "summary.json"
        self._closed = False
        atexit.register(self.close)

    # ---- starting -----------------------------------------------------------------------
    def start_hub(self) -> subprocess.Popen:
        scen = self.dir / "scenario.json"
        scen.write_text(json.dumps(self.scenario.to_dict()))
        hub_mode = "router" if self.mode == "client" else "peer"
        cmd = skycell_cmd() + [
            "hub", "--scenario-json", str(scen), "--mode", hub_mode,
            "--listen", self.endpoint, "--summary-json", str(self.summary_path),
            "--exit-with-parent", *self.credential_args("hub"),
        ]  # fmt: skip
        if self.progress:
            cmd.append("--progress")
        if self.verbose:
            cmd.append("--verbose")
        if self.log:
            cmd += ["--log", str(self.log)]
        cmd += self.hub_args
        self.hub = subprocess.Popen(
            cmd, stdout=subprocess.PIPE if self.progress else subprocess.DEVNULL,
            stderr=open(self.dir / "hub.log", "wb"),  # noqa: SIM115 - the child owns it
            stdin=subprocess.DEVNULL, process_group=0, text=self.progress,
        )  # fmt: skip
        self.pgid = self.hub.pid
        return self.hub

    def credential_args(self, name: str) -> list[str]:
        """--ca/--cert/--key of member `name` (hub, agent-J), or --insecure."""
        d = self.credentials
        if d is None:
            return ["--insecure"]
        if not (d / f"{name}.pem").is_file():
            raise ValueError(f"no credentials for {name!r} in {d} (the swarm has {self.n} agents)")
        return ["--ca", str(d / "ca.pem"), "--cert", str(d / f"{name}.pem"),
                "--key", str(d / f"{name}.key")]  # fmt: skip

    def agent_cmd(self, extra: Sequence[str] = (), index: int = 0) -> list[str]:
        """The agent's command line; in a secure swarm with agent-J's credentials, J the
        --want-id in `extra` or else `index` (the J-th agent spawned)."""
        extra = list(extra)
        j = int(extra[extra.index("--want-id") + 1]) if "--want-id" in extra else index
        sw = self.scenario.swarm
        cmd = skycell_cmd() + [
            "agent", "--mode", self.mode, "--connect", self.endpoint,
            "--prefix", sw.key_prefix, "--lease-s", str(sw.lease_s),
            "--method", self.scenario.method, "--join-timeout", str(sw.join_timeout_s),
            *self.credential_args(f"agent-{j}"),
        ]  # fmt: skip
        if self.mode == "client":
            cmd += ["--listen", "none"]
        if self.learn:
            cmd.append("--learn")
        if self.checkpoint == AGENTS_CHOOSE:
            pass  # as compose's agents: each picks the shipped agents the Welcome fits
        elif self.checkpoint:
            cmd += ["--checkpoint", str(self.checkpoint)]
        else:  # `up` already chose: the agents must not pick the shipped ones themselves
            cmd += ["--untrained"]
        if self.verbose:
            cmd.append("--verbose")
        return cmd + self.agent_args + list(extra)

    def start_forkserver(self) -> None:
        kw: dict[str, Any] = {}
        if self.pgid is not None and self._group_alive():
            kw["process_group"] = self.pgid
        self.forkserver = subprocess.Popen(
            [sys.executable, "-m", "skycell.tools.forkserver"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
            stderr=open(self.dir / "forkserver.log", "wb"), **kw,  # noqa: SIM115
        )  # fmt: skip

    def spawn_agent(self, extra: Sequence[str] = (), name: str | None = None) -> Any:
        """Start one more agent process (forked by the fork server, or a fresh interpreter
        when `fork` is off or the server is gone)."""
        i = len(self.agents)
        name = name or f"agent-{i}"
        log = self.dir / f"{name}.log"
        extra = ["--health-file", str(self.dir / f"{name}.id"), *extra]
        fs = self.forkserver
        if self.fork and fs is not None and fs.poll() is None:
            argv = self.agent_cmd(extra, i)[len(skycell_cmd()) :]
            fs.stdin.write(json.dumps({"argv": argv, "log": str(log)}) + "\n")
            fs.stdin.flush()
            child = Child(int(fs.stdout.readline()))
            self.agents.append(child)
            return child
        logf = open(log, "wb")  # noqa: SIM115
        kw: dict[str, Any] = {}
        if self.pgid is not None and self._group_alive():
            kw["process_group"] = self.pgid
        else:
            kw["process_group"] = 0
        try:
            p = subprocess.Popen(
                self.agent_cmd(extra, i),
                stdout=logf,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                **kw,
            )
        except PermissionError:  # the group vanished between the check and the spawn
            kw.pop("process_group", None)
            p = subprocess.Popen(
                self.agent_cmd(extra, i),
                stdout=logf,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                process_group=0,
            )
        self.agents.append(p)
        return p

    def agent_id(self, i: int, timeout: float = 30.0) -> int:
        """The id the hub gave the i-th spawned agent (it writes it once ready)."""
        f = self.dir / f"agent-{i}.id"
        t_end = time.monotonic() + timeout
        while not (f.is_file() and f.read_text().strip()):
            if time.monotonic() > t_end:
                raise TimeoutError(f"agent-{i} never became ready")
            time.sleep(0.02)
        return int(f.read_text())

    def _group_alive(self) -> bool:
        try:
            os.killpg(self.pgid, 0)
            return True
        except (ProcessLookupError, PermissionError, TypeError):
            return False

    def start(self) -> Swarm:
        self.start_hub()
        if self.fork:
            self.start_forkserver()
        for _ in range(self.n):
            self.spawn_agent()
        return self

    # ---- waiting ------------------------------------------------------------------------
    def wait(self, timeout: float | None = None, on_progress: Any = None) -> dict[str, Any]:
        """Until the hub exits; returns its summary (raises if it wrote none)."""
        hub = self.hub
        assert hub is not None
        if on_progress is not None and hub.stdout is not None:
            for line in hub.stdout:
                if line.startswith("@progress "):
                    _, ep, done, total = line.split()
                    on_progress(int(ep), int(done), int(total))
        rc = hub.wait(timeout=timeout)
        self.hub_rc = rc
        if not self.summary_path.is_file():
            tail = (self.dir / "hub.log").read_text(errors="replace")[-3000:]
            raise RuntimeError(f"the hub exited with status {rc} and wrote no summary:\n{tail}")
        return json.loads(self.summary_path.read_text())

    def wait_agents(self, timeout: float = 10.0) -> list[int | None]:
        t_end = time.monotonic() + timeout
        for p in self.agents:
            try:
                p.wait(timeout=max(0.01, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        return [p.poll() for p in self.agents]

    def logs(self) -> str:
        return "\n".join(
            f"--- {f.name}\n{f.read_text(errors='replace')[-2000:]}"
            for f in sorted(self.dir.glob("*.log"))
        )

    # ---- stopping -----------------------------------------------------------------------
    def procs(self) -> list[Any]:
        return [p for p in [self.hub, self.forkserver, *self.agents] if p is not None]

    def terminate(self, grace: float = GRACE_S) -> None:
        """SIGTERM to every process (the group and each one), SIGKILL after `grace`."""
        live = [p for p in self.procs() if p.poll() is None]
        if self.pgid is not None:
            try:
                os.killpg(self.pgid, signal.SIGTERM)
            except (ProcessLookupError, PermissionError):
                pass
        for p in live:
            if p.poll() is None:
                try:
                    p.send_signal(signal.SIGCONT)  # a stopped process cannot act on SIGTERM
                    p.terminate()
                except ProcessLookupError:
                    pass
        t_end = time.monotonic() + grace
        for p in live:
            try:
                p.wait(timeout=max(0.01, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for p in live:
            if p.poll() is None:
                p.kill()
        if self.pgid is not None:
            try:
                os.killpg(self.pgid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        for p in live:
            try:
                p.wait(timeout=2)
            except subprocess.TimeoutExpired:
                pass

    def close(self, keep_dir: bool = False) -> None:
        if self._closed:
            return
        self._closed = True
        self.terminate()
        for p in (self.hub, self.forkserver):
            for f in (p.stdin, p.stdout) if p is not None else ():
                if f is not None:
                    try:
                        f.close()
                    except OSError:
                        pass
        atexit.unregister(self.close)
        if self._own_dir and not keep_dir:
            shutil.rmtree(self.dir, ignore_errors=True)

    def __enter__(self) -> Swarm:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def run_zenoh(
    scenario: Any,
    checkpoint: str | None = None,
    learn: bool = False,
    progress: bool = True,
    log: str | None = None,
    mode: str = "peer",
    timeout: float | None = None,
    allow_model_mismatch: bool = False,
    secure: bool = True,
) -> dict[str, Any]:
    """`skycell up`: start the swarm, stream progress, return the hub's summary. Secure by
    default: credentials made for this run only, deleted with its folder."""
    from skycell.tools.progress import progress_bar as tqdm  # a bar on a tty, lines in a log

    swarm = Swarm(
        scenario,
        learn=learn,
        checkpoint=checkpoint,
        log=log,
        mode=mode,
        progress=True,
        secure=secure,
        agent_args=["--allow-model-mismatch"] if allow_model_mismatch else [],
    )
    old_term = signal.getsignal(signal.SIGTERM)
    old_int = signal.getsignal(signal.SIGINT)

    got: list[int] = []  # the signal that stopped us

    def on_term(signum: int, _frame: Any) -> None:
        got.append(signum)
        raise KeyboardInterrupt  # run the same clean-up as Ctrl-C

    try:
        signal.signal(signal.SIGTERM, on_term)
        # Ctrl-C must stop the swarm even where the parent started us with SIGINT ignored
        # (a background job of a non-interactive shell, as CI runs are): Python then leaves
        # it ignored and the run would go on to its last step.
        signal.signal(signal.SIGINT, signal.default_int_handler)
    except ValueError:  # not the main thread
        old_term = old_int = None
    bar = tqdm(
        total=scenario.episodes * (scenario.world.steps + 1),
        desc=f"up zenoh {scenario.method} x{swarm.n}",
        unit="step",
        disable=not progress,
        leave=False,
    )
    try:
        swarm.start()

        started = []

        def on_progress(ep: int, done: int, total: int) -> None:
            if not started:  # the rate and ETA count from step 0, not from the launch
                started.append(True)
                bar.reset(total=total)
            bar.set_postfix(episode=ep, refresh=False)
            bar.update(done - bar.n)

        try:
            out = swarm.wait(timeout=timeout, on_progress=on_progress)
        except RuntimeError:
            print(swarm.logs(), file=sys.stderr)
            raise
        swarm.wait_agents(timeout=5.0)
        return out
    except KeyboardInterrupt:  # SIGINT or SIGTERM: the hub writes its summary so far
        from skycell.tools.interrupted import Interrupted, summary_so_far

        signum = got[0] if got else signal.SIGINT
        bar.close()
        swarm.terminate()
        raise Interrupted(signum, summary_so_far(swarm.summary_path, signum)) from None
    finally:
        bar.close()
        swarm.close()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
            signal.signal(signal.SIGINT, old_int)
