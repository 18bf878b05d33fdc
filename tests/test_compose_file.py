"""compose.yaml and the Dockerfile as Compose 1.29 and the Compose Specification read them,
with no engine needed (issue 20's papercuts); the real `compose up` is test_compose_e2e.py.

The schema is the Compose Specification's JSON schema that docker-compose itself validates
every file against (Debian's docker-compose ships it as compose/config/compose_spec.json); no
copy of it is kept here, so these tests skip, saying why, where docker-compose is not
installed.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = yaml.safe_load((ROOT / "compose.yaml").read_text())
SYSTEM_PYTHON = "/usr/bin/python3"  # the interpreter Debian's docker-compose runs on


def _compose_schema() -> Path | None:
    """docker-compose's own copy of the Compose Specification schema, or None."""
    if not Path(SYSTEM_PYTHON).exists():
        return None
    r = subprocess.run(
        [SYSTEM_PYTHON, "-c", "import compose.config, os; print(os.path.dirname("
         "compose.config.__file__))"],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    path = Path(r.stdout.strip()) / "compose_spec.json"
    return path if r.returncode == 0 and path.is_file() else None


SCHEMA = _compose_schema()


def test_no_top_level_name_and_every_agent_has_only_its_volume_free_config():
    """Compose 1.x refuses a top-level `name:`; the image declares no VOLUME, so no agent
    gets an anonymous volume; only the hub mounts one, the named `runs`."""
    assert "name" not in COMPOSE
    docker = (ROOT / "Dockerfile").read_text()
    assert not [ln for ln in docker.splitlines() if ln.strip().upper().startswith("VOLUME")]
    for svc, spec in COMPOSE["services"].items():
        vols = spec.get("volumes", [])
        assert vols == (["runs:/data"] if svc == "hub" else []), (svc, vols)
    assert list(COMPOSE["volumes"]) == ["runs"]


def test_each_agent_service_names_its_own_id():
    """SKYCELL_AGENT_ID per service: an agent given another's certificate refuses to start."""
    for j in range(8):
        spec = COMPOSE["services"][f"agent-{j}"]
        assert spec["environment"] == {"SKYCELL_AGENT_ID": str(j)}
        assert {s["source"] for s in spec["secrets"]} == {"ca", f"agent-{j}-cert",
                                                          f"agent-{j}-key"}  # fmt: skip


def test_the_dockerfile_takes_its_base_and_torch_source_as_build_args():
    docker = (ROOT / "Dockerfile").read_text()
    assert "ARG BASE_IMAGE=python:3.11-slim" in docker
    assert "ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu" in docker
    assert "ARG WHEELS=" in docker and "--no-index" in docker
    # two stages: the final one copies only the venv from the build stage
    froms = [ln for ln in docker.splitlines() if ln.startswith("FROM ")]
    assert froms == ["FROM ${BASE_IMAGE} AS build", "FROM ${BASE_IMAGE}"]
    final = docker.split("FROM ${BASE_IMAGE}\n", 1)[1]
    assert "COPY --from=build /opt/skycell /opt/skycell" in final
    assert "COPY . " not in final and "WHEELS" not in final


@pytest.mark.skipif(SCHEMA is None, reason="docker-compose (and its compose_spec.json) absent")
def test_compose_yaml_is_valid_under_the_compose_specification_schema(tmp_path):
    """Validated with docker-compose's own schema and jsonschema (Debian's python3); a
    top-level key the schema does not know fails, as the check below shows."""
    script = (
        "import json, sys, yaml, jsonschema\n"
        "schema = json.load(open(sys.argv[1]))\n"
        "doc = yaml.safe_load(open(sys.argv[2]))\n"
        "errors = list(jsonschema.Draft7Validator(schema).iter_errors(doc))\n"
        "print('; '.join(e.message for e in errors))\n"
        "sys.exit(1 if errors else 0)\n"
    )
    r = subprocess.run([SYSTEM_PYTHON, "-c", script, str(SCHEMA), str(ROOT / "compose.yaml")],
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({**COMPOSE, "nonsense": 1}))
    r = subprocess.run([SYSTEM_PYTHON, "-c", script, str(SCHEMA), str(bad)],
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 1 and "nonsense" in r.stdout


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose absent")
def test_docker_compose_1_accepts_the_file(tmp_path):
    """`docker-compose config` (Compose 1.29 here) reads the file and resolves its variables;
    with a top-level `name:` it refuses, as it did before issue 20."""
    env = {**os.environ, "SKYCELL_CREDENTIALS": str(tmp_path), "SKYCELL_IMAGE": "x:1"}
    r = subprocess.run(["docker-compose", "-p", "skycell", "-f", str(ROOT / "compose.yaml"),
                        "config"], capture_output=True, text=True, timeout=60, env=env)  # fmt: skip
    assert r.returncode == 0, r.stderr
    resolved = yaml.safe_load(r.stdout)
    assert resolved["services"]["hub"]["image"] == "x:1"
    assert resolved["services"]["agent-3"]["environment"] == {"SKYCELL_AGENT_ID": "3"}
    named = tmp_path / "named.yaml"
    named.write_text("name: skycell\n" + (ROOT / "compose.yaml").read_text())
    r = subprocess.run(["docker-compose", "-f", str(named), "config", "-q"],
                       capture_output=True, text=True, timeout=60, env=env)  # fmt: skip
    assert r.returncode != 0 and "name" in r.stderr


def test_the_agent_takes_its_id_from_the_environment(tmp_path):
    """compose's SKYCELL_AGENT_ID is --want-id's default; a certificate naming another agent
    is refused before any network is opened: one line, exit status 2."""
    from skycell.tools.swarm.credentials import init

    creds = init(tmp_path / "c", 8)
    env = {**os.environ, "SKYCELL_AGENT_ID": "3"}
    cmd = ["skycell", "agent", "--mode", "client", "--connect", "tls/127.0.0.1:9",
           "--listen", "none", "--join-timeout", "2", "--ca", str(creds / "ca.pem"),
           "--cert", str(creds / "agent-5.pem"), "--key", str(creds / "agent-5.key")]  # fmt: skip
    exe = str(Path(sys.executable).parent / "skycell")
    r = subprocess.run([exe, *cmd[1:]], capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "agent-5's; this is agent 3" in lines[0], r.stderr
