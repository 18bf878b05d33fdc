"""`docker compose up` for real: the image built with no registry, the hub and 8 agents in
containers over mutual TLS, and the faults and bad input a container user meets (issue 20).

It runs only where a Docker engine is reachable and SKYCELL_COMPOSE_TEST=1 is set
(`make compose-test`; `.ci/run` runs it as a step of its own after `make test`), so the suite
stays short. Everything is real: the image is built from a base made of Debian's packages
(.ci/docker-base.sh) and a wheel folder filled on the host with `pip download`, with no network
inside the build (`--network none`); the build context holds the files a fresh clone has (git's
tracked and untracked-not-ignored files), so what is tested is what a user builds. Compose is
`docker compose` where installed, else `docker-compose` (Debian's 1.29).

Each swarm is a compose project of its own (`-p skycell-test-...`), taken down with its
volume at the end of its test.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import tomllib
import uuid
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
IMAGE = os.environ.get("SKYCELL_COMPOSE_IMAGE", "skycell:compose-test")
BROKEN = IMAGE + "-broken"
BASE = os.environ.get("SKYCELL_COMPOSE_BASE", "skycell-base:bookworm")
CACHE = ROOT / "build" / "compose"  # the wheel folder (kept between runs) and the timings
STEPS = 1500
AGENTS = 8
SKYCELL = [sys.executable, "-m", "skycell.tools.cli"]


def _run(cmd: list[str], timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, **kw)


def compose_command() -> list[str] | None:
    """`docker compose` (v2) where it answers, else `docker-compose` (1.x), else None."""
    if shutil.which("docker"):
        try:
            if _run(["docker", "compose", "version"], timeout=20).returncode == 0:
                return ["docker", "compose"]
        except subprocess.TimeoutExpired:
            pass
    return ["docker-compose"] if shutil.which("docker-compose") else None


def why_not() -> str | None:
    """Why the compose test cannot run here, in one line; None where it can."""
    if os.environ.get("SKYCELL_COMPOSE_TEST") != "1":
        return "compose test: set SKYCELL_COMPOSE_TEST=1 (make compose-test) to run it"
    if shutil.which("docker") is None:
        return "compose test: no docker client installed"
    try:
        info = _run(["docker", "info", "--format", "{{.ServerVersion}}"], timeout=30)
    except subprocess.TimeoutExpired:
        return "compose test: the Docker engine does not answer (docker info timed out)"
    if info.returncode != 0:
        last = (info.stderr.strip().splitlines() or ["?"])[-1]
        return f"compose test: no Docker engine reachable: {last}"
    if compose_command() is None:
        return "compose test: neither `docker compose` nor `docker-compose` is installed"
    return None


WHY_NOT = why_not()
pytestmark = [pytest.mark.skipif(WHY_NOT is not None, reason=WHY_NOT or ""), pytest.mark.slow]
COMPOSE = compose_command() or ["docker-compose"]
TIMES: dict[str, float] = {}


def _record(key: str, value: float) -> None:
    """Timings for docs/BENCHMARKS.md, in build/compose/times.json."""
    TIMES[key] = round(value, 2)
    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / "times.json"
    old = json.loads(path.read_text()) if path.is_file() else {}
    path.write_text(json.dumps({**old, **TIMES}, indent=1))


# ---- the image -----------------------------------------------------------------------------
def fill_wheels(dest: Path) -> None:
    """Every wheel the build installs (torch, the dependencies, the build backend), fetched on
    the host by pip as configured here, for the host's Python: the image's is 3.11 too."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    wanted = [
        *project["project"]["dependencies"],
        *project["build-system"]["requires"],
        "wheel",
    ]
    dest.mkdir(parents=True, exist_ok=True)
    r = _run([sys.executable, "-m", "pip", "download", "-q", "-d", str(dest), *wanted], 1200)
    assert r.returncode == 0, f"pip download failed: {r.stderr[-2000:]}"


def fresh_clone_context(dest: Path, wheels: Path) -> None:
    """The files a clone of this work tree would have (tracked and untracked-not-ignored:
    no .venv, runs, credentials), and the wheel folder as `wheels/`."""
    files = _run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                 cwd=ROOT).stdout.split("\0")  # fmt: skip
    for name in filter(None, files):
        src = ROOT / name
        if src.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)
    (dest / "wheels").mkdir()
    for whl in wheels.iterdir():
        try:
            os.link(whl, dest / "wheels" / whl.name)
        except OSError:
            shutil.copy2(whl, dest / "wheels" / whl.name)


def docker_build(context: Path, tag: str, *args: str, dockerfile: Path | None = None) -> float:
    t = time.perf_counter()
    cmd = ["docker", "build", "--network", "none", "-t", tag, *args]
    if dockerfile is not None:
        cmd += ["-f", str(dockerfile)]
    r = _run([*cmd, str(context)], timeout=1800)
    if r.returncode != 0:
        pytest.fail(f"docker build {tag} failed:\n{(r.stdout + r.stderr)[-3000:]}")
    return time.perf_counter() - t


@pytest.fixture(scope="module")
def image(tmp_path_factory) -> str:
    if os.environ.get("SKYCELL_COMPOSE_NO_BUILD") == "1":  # iterate on the tests: image as is
        assert _run(["docker", "image", "inspect", IMAGE]).returncode == 0, f"no image {IMAGE}"
        return IMAGE
    t0 = time.perf_counter()
    cold = _run(["docker", "image", "inspect", BASE]).returncode != 0
    r = _run(["bash", str(ROOT / ".ci" / "docker-base.sh"), BASE], timeout=1800)
    assert r.returncode == 0, f"base image: {r.stdout}{r.stderr}"
    fill_wheels(CACHE / "wheels")
    ctx = tmp_path_factory.mktemp("context")
    fresh_clone_context(ctx, CACHE / "wheels")
    build_s = docker_build(
        ctx, IMAGE, "--build-arg", f"BASE_IMAGE={BASE}", "--build-arg", "WHEELS=wheels"
    )
    _record("image_cold_s" if cold else "image_warm_s", time.perf_counter() - t0)
    _record("docker_build_cold_s" if cold else "docker_build_warm_s", build_s)
    return IMAGE


@pytest.fixture(scope="module")
def credentials(tmp_path_factory) -> Path:
    """`skycell credentials init`, the keys readable by the image's user (uid 1000)."""
    d = tmp_path_factory.mktemp("swarm") / "credentials"
    r = _run([*SKYCELL, "credentials", "init", str(d), "--agents", str(AGENTS)])
    assert r.returncode == 0, r.stderr
    for f in d.iterdir():
        if os.geteuid() == 0:
            os.chown(f, 1000, -1)
        else:
            f.chmod(0o644)
    return d


# ---- a compose project -----------------------------------------------------------------------
class ComposeFailure(AssertionError):
    """A container of the swarm failed: its name, exit status and its own last log lines."""


class Swarm:
    def __init__(self, name: str, credentials: Path, image: str, **env: str):
        self.project = f"skycell-test-{name}-{uuid.uuid4().hex[:6]}"
        self.env = {
            **os.environ,
            "SKYCELL_IMAGE": image,
            "SKYCELL_CREDENTIALS": str(credentials),
            **env,
        }
        self.image = image
        self.volume = f"{self.project}_runs"

    def compose(self, *args: str, timeout: float = 180) -> subprocess.CompletedProcess:
        cmd = [*COMPOSE, "-p", self.project, "-f", str(ROOT / "compose.yaml"), *args]
        return _run(cmd, timeout=timeout, env=self.env, cwd=ROOT)

    def up(self, *services: str, no_deps: bool = False) -> subprocess.CompletedProcess:
        r = self.compose("up", "-d", "--no-build", *(["--no-deps"] if no_deps else []), *services)
        if r.returncode != 0:
            raise ComposeFailure(f"compose up: {r.stdout}{r.stderr}{self.failures_text()}")
        return r

    def containers(self) -> dict[str, dict]:
        """`docker inspect` of the project's containers, by service."""
        ids = _run(["docker", "ps", "-aq", "--filter",
                    f"label=com.docker.compose.project={self.project}"]).stdout.split()  # fmt: skip
        if not ids:
            return {}
        info = json.loads(_run(["docker", "inspect", *ids]).stdout)
        return {c["Config"]["Labels"]["com.docker.compose.service"]: c for c in info}

    def logs(self, service: str) -> str:
        c = self.containers().get(service)
        if c is None:
            return ""
        # both streams, in the order the lines were written (docker's timestamps)
        r = _run(["docker", "logs", "--timestamps", c["Id"]])
        lines = [ln for ln in (r.stdout + r.stderr).splitlines() if ln]
        lines.sort(key=lambda ln: ln.split(" ", 1)[0])
        return "".join(ln.split(" ", 1)[1] + "\n" if " " in ln else "\n" for ln in lines)

    def failed(self) -> dict[str, int]:
        """Services whose container exited non-zero for good: the hub (never restarted), or
        an agent whose restart policy is spent."""
        out = {}
        for svc, c in self.containers().items():
            st, policy = c["State"], c["HostConfig"]["RestartPolicy"]
            if st["Status"] != "exited" or st["ExitCode"] == 0:
                continue
            spent = policy["Name"] in ("", "no") or c["RestartCount"] >= policy.get(
                "MaximumRetryCount", 0
            )
            if svc == "hub" or spent:
                out[svc] = st["ExitCode"]
        return out

    def failures_text(self) -> str:
        lines = []
        for svc, code in sorted(self.failed().items()):
            tail = "\n    ".join(self.logs(svc).strip().splitlines()[-6:])
            lines.append(f"\n{svc} exited {code}:\n    {tail}")
        return "".join(lines)

    def wait(self, done, timeout: float, what: str) -> None:
        """Until `done()`; a container failed for good first: ComposeFailure with its own
        error; past `timeout`: a failure that says what was awaited."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if done():
                return
            if self.failed() and not done():
                raise ComposeFailure(f"while waiting for {what}:{self.failures_text()}")
            time.sleep(1.0)
        pytest.fail(f"{self.project}: no {what} within {timeout:.0f} s")

    def hub_ended(self) -> bool:
        hub = self.containers().get("hub")
        return hub is not None and hub["State"]["Status"] == "exited"

    def all_ready(self) -> bool:
        """All agents ready: the hub has logged each one's liveliness token."""
        log = self.logs("hub")
        return all(f"ready {{'agent': {j}}}" in log for j in range(AGENTS))

    def wait_end(self, timeout: float = 600) -> None:
        self.wait(self.hub_ended, timeout, "end of the hub")
        if self.failed():
            raise ComposeFailure(f"the run ended:{self.failures_text()}")

    def volume_files(self, dest: Path) -> Path:
        """The `runs` volume's files copied to dest (a throwaway container of the image)."""
        dest.mkdir(parents=True, exist_ok=True)
        r = _run(["docker", "run", "--rm", "--user", "0", "--entrypoint", "sh",
                  "-v", f"{self.volume}:/data:ro", "-v", f"{dest}:/out", self.image,
                  "-c", "cp -a /data/. /out/ && chown -R $(stat -c %u /out) /out"])  # fmt: skip
        assert r.returncode == 0, r.stderr
        return dest

    def in_image(self, *args: str) -> subprocess.CompletedProcess:
        """`skycell ARGS` in a throwaway container with the `runs` volume at /data."""
        return _run(["docker", "run", "--rm", "-v", f"{self.volume}:/data", self.image, *args])

    def down(self) -> None:
        self.compose("down", "-v", "--remove-orphans", "-t", "10")


@pytest.fixture
def swarms(credentials):
    made: list[Swarm] = []

    def make(name: str, creds: Path | None = None, image: str = IMAGE, **env: str) -> Swarm:
        s = Swarm(name, creds or credentials, image, **env)
        made.append(s)
        return s

    yield make
    for s in made:
        s.down()


def _no_warnings(text: str) -> list[str]:
    return [line for line in text.splitlines() if "WARNING" in line or "Traceback" in line]


# ---- the run -------------------------------------------------------------------------------------
def test_compose_up_flies_the_swarm_to_the_end(image, swarms, tmp_path):
    from skycell.tools.summary import format_table

    s = swarms("run")
    t0 = time.perf_counter()
    s.up()
    s.wait_end(timeout=900)
    wall = time.perf_counter() - t0
    info = s.containers()
    assert set(info) == {"hub", *[f"agent-{j}" for j in range(AGENTS)]}
    assert {svc: c["State"]["ExitCode"] for svc, c in info.items()} == dict.fromkeys(info, 0)
    files = s.volume_files(tmp_path / "runs")
    summary = json.loads((files / "summary.json").read_text())
    assert summary["agents"] == AGENTS and summary["steps"] == STEPS
    assert summary["missed_actions"] == 0 and "interrupted" not in summary
    _record("compose_run_wall_s", wall)
    _record("compose_steps_per_second", summary["steps_per_second"])

    # the hub's log ends with the table `make run` prints, the very summary's, and the replay
    hub_log = s.logs("hub").rstrip()
    table = format_table(summary, f"hub paper-gmm: {AGENTS} agents, cmad, reward 'ee'")
    head, last = hub_log.rsplit("\n", 1)
    assert head.endswith(table), hub_log[-3000:]
    assert last.startswith("replay it: ") and " replay /data/run.mcap " in last, last
    # a normal end logs no warning, hub or agent
    for svc in info:
        assert _no_warnings(s.logs(svc)) == [], svc
        if svc != "hub":
            assert "flying the shipped cmad agents" in s.logs(svc)

    # no container but the hub has a volume, and that one is the project's `runs`
    for svc, c in info.items():
        vols = [m["Name"] for m in c["Mounts"] if m["Type"] == "volume"]
        assert vols == ([s.volume] if svc == "hub" else []), (svc, vols)

    # the recording: its overhead (read in the image) is the summary's; replay converts it
    oh = s.in_image("overhead", "/data/run.mcap", "--json")
    assert oh.returncode == 0, oh.stderr
    report = json.loads(oh.stdout)
    for key in ("overhead_payload_bits", "overhead_wire_bits", "overhead_messages",
                "overhead_bits_per_uav_step", "paper_bound_bits_per_uav_step"):  # fmt: skip
        assert report[key] == pytest.approx(summary[key]), key
    assert report["overhead_payload_bits"] > 0
    rrd = tmp_path / "run.rrd"
    r = _run([*SKYCELL, "replay", str(files / "run.mcap"), "--save", str(rrd)], timeout=300)
    assert r.returncode == 0, r.stderr
    assert rrd.stat().st_size > 100_000 and rrd.read_bytes()[:4] == b"RRF2"


def test_compose_down_mid_run_leaves_an_interrupted_summary(image, swarms, tmp_path):
    s = swarms("down")
    s.up()
    s.wait(s.all_ready, 300, "all agents ready")
    time.sleep(3.0)
    r = s.compose("down", "-t", "20")  # SIGTERM; the volume stays
    assert r.returncode == 0, r.stderr
    assert s.containers() == {}
    files = s.volume_files(tmp_path / "runs")
    summary = json.loads((files / "summary.json").read_text())
    assert summary["interrupted"] == "SIGTERM"
    assert 0 < summary["steps"] < STEPS
    oh = _run([*SKYCELL, "overhead", str(files / "run.mcap"), "--json"], timeout=120)
    assert oh.returncode == 0, oh.stderr
    assert json.loads(oh.stdout)["overhead_payload_bits"] > 0


def test_an_agent_killed_inside_its_container_comes_back_with_its_id(image, swarms, tmp_path):
    s = swarms("kill")
    s.up()
    s.wait(s.all_ready, 300, "all agents ready")
    time.sleep(2.0)
    agent = s.containers()["agent-3"]["Id"]
    # PID 1 is the container's init; its child is `skycell agent`: SIGKILL that one, as a
    # crash would (`docker kill` would be a manual stop, which no restart policy restarts)
    kill = ("import os, signal; c = open('/proc/1/task/1/children').read().split(); "
            "[os.kill(int(p), signal.SIGKILL) for p in c]; print(c)")  # fmt: skip
    r = _run(["docker", "exec", agent, "python3", "-c", kill])
    assert r.returncode == 0 and r.stdout.strip() not in ("", "[]"), r
    s.wait_end(timeout=900)
    info = s.containers()
    assert info["agent-3"]["RestartCount"] == 1
    assert info["agent-3"]["State"]["ExitCode"] == 0
    assert all(c["RestartCount"] == 0 for svc, c in info.items() if svc != "agent-3")
    hub_log = s.logs("hub")
    assert "'agent': 3, " in hub_log and "'rejoin': True" in hub_log
    rejoins = [ln for ln in hub_log.splitlines() if "join {" in ln and "'rejoin': True" in ln]
    assert len(rejoins) == 1 and "'agent': 3," in rejoins[0], rejoins
    assert s.logs("agent-3").count("agent 3: flying the shipped") == 2
    files = s.volume_files(tmp_path / "runs")
    summary = json.loads((files / "summary.json").read_text())
    assert summary["agents"] == AGENTS and summary["steps"] == STEPS


# ---- bad input -----------------------------------------------------------------------------------
def _swapped(credentials: Path, dest: Path, pairs: dict[str, str]) -> Path:
    """A copy of the credentials with some files replaced by others' (name -> name)."""
    shutil.copytree(credentials, dest)
    for target, source in pairs.items():
        shutil.copy2(credentials / source, dest / target)
    for f in dest.iterdir():  # readable by the image's user, as the originals
        if os.geteuid() == 0:
            os.chown(f, 1000, -1)
    return dest


def _exits_with_one_line(s: Swarm, service: str, expect: str, timeout: float = 240) -> None:
    """The service's container exits non-zero for good, every attempt logging one line (the
    reason), and compose's ps says it exited."""
    s.wait(lambda: service in s.failed(), timeout, f"{service} to exit")
    raise_ok = s.failed()[service]
    assert raise_ok != 0
    lines = [ln for ln in s.logs(service).splitlines() if ln.strip()]
    assert lines and all(expect in ln for ln in lines), lines
    ps = s.compose("ps", service)
    assert f"Exit {raise_ok}" in ps.stdout or f"exited ({raise_ok})" in ps.stdout.lower(), ps.stdout


def test_an_agent_with_another_agents_credential_is_refused(image, swarms, credentials, tmp_path):
    creds = _swapped(credentials, tmp_path / "c", {"agent-3.pem": "agent-5.pem",
                                                  "agent-3.key": "agent-5.key"})  # fmt: skip
    s = swarms("other-cert", creds)
    s.up("agent-3", no_deps=True)
    _exits_with_one_line(s, "agent-3", "agent-5's; this is agent 3")


def test_an_agent_with_another_agents_key_is_refused(image, swarms, credentials, tmp_path):
    creds = _swapped(credentials, tmp_path / "c", {"agent-3.key": "agent-5.key"})
    s = swarms("other-key", creds)
    s.up("agent-3", no_deps=True)
    _exits_with_one_line(s, "agent-3", "not the key of --cert")


def test_a_hub_with_an_agents_credential_exits_with_its_reason(image, swarms, credentials,
                                                               tmp_path):  # fmt: skip
    creds = _swapped(credentials, tmp_path / "c", {"hub.pem": "agent-0.pem",
                                                  "hub.key": "agent-0.key"})  # fmt: skip
    s = swarms("hub-cert", creds)
    t0 = time.monotonic()
    with pytest.raises(ComposeFailure) as err:
        s.up()
        s.wait_end(timeout=240)
    assert "hub exited 2" in str(err.value) and "the hub needs hub's" in str(err.value)
    assert time.monotonic() - t0 < 120
    assert [ln for ln in s.logs("hub").splitlines() if ln.strip()] == [
        ln for ln in s.logs("hub").splitlines() if "the hub needs hub's" in ln
    ]


def test_a_missing_credentials_folder_is_named(image, swarms, tmp_path):
    s = swarms("no-creds", tmp_path / "nowhere")
    t0 = time.monotonic()
    with pytest.raises(ComposeFailure) as err:
        s.up()
    assert "nowhere/ca.pem" in str(err.value)
    assert time.monotonic() - t0 < 120
    assert all(c["State"]["Status"] != "running" for c in s.containers().values())


def test_an_agent_that_cannot_reach_the_hub_exits_with_its_reason(image, swarms):
    s = swarms("no-hub", SKYCELL_JOIN_TIMEOUT="4")
    s.up("agent-0", no_deps=True)
    _exits_with_one_line(s, "agent-0", "skycell agent:")
    assert s.containers()["agent-0"]["State"]["Health"]["Status"] != "healthy"


# ---- the image -----------------------------------------------------------------------------------
def test_a_broken_image_fails_with_the_containers_own_error(image, swarms, tmp_path):
    """An image missing a dependency: the test's harness reports the container's own error
    (the import that failed), not a time-out."""
    (tmp_path / "Dockerfile").write_text(
        f"FROM {image}\nUSER root\nRUN pip uninstall -y -q msgpack\nUSER skycell\n"
    )
    docker_build(tmp_path, BROKEN)
    s = swarms("broken", image=BROKEN)
    t0 = time.monotonic()
    with pytest.raises(ComposeFailure) as err:
        s.up()
        s.wait_end(timeout=600)
    assert "No module named 'msgpack'" in str(err.value), str(err.value)
    assert "hub exited 1" in str(err.value)
    assert time.monotonic() - t0 < 120
    _run(["docker", "image", "rm", BROKEN])


def test_the_image_holds_nothing_of_the_build(image):
    """No sources, no wheels, no pip configuration or cache, no test or dev packages, no
    VOLUME; the shipped checkpoints are inside the installed package."""
    script = (
        "set -e; test ! -e /src; test ! -e /wheels; "
        "! find / -xdev \\( -name '*.whl' -o -name pip.conf -o -name constraints.txt \\) "
        "-print | grep .; test ! -d /root/.cache/pip; "
        "python3 -c 'import skycell.checkpoints, pathlib; "
        "p = pathlib.Path(skycell.checkpoints.__path__[0]); "
        'assert len(list(p.glob("*/*/*/*.pt"))) >= 6, p\'; '
        "! python3 -c 'import pytest' 2>/dev/null; "
        "! python3 -c 'import hypothesis' 2>/dev/null; echo clean"
    )
    r = _run(["docker", "run", "--rm", "--user", "0", "--entrypoint", "sh", image, "-c", script])
    assert r.returncode == 0 and r.stdout.strip().endswith("clean"), r.stdout + r.stderr
    cfg = json.loads(_run(["docker", "image", "inspect", image]).stdout)[0]["Config"]
    assert not cfg.get("Volumes") and cfg["Entrypoint"] == ["skycell"]
    assert cfg["User"] == "skycell"
