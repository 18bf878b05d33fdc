#!/usr/bin/env bash
# A Docker engine for the compose test (tests/test_compose_e2e.py), where one can be had:
# one already answering, or Debian's docker.io and docker-compose (installed if missing, as
# root) with `dockerd` started by hand in the background (no systemd), and debootstrap for the
# test's base image. Prints one line; exit 0 when `docker info` answers, else 1 with the reason.
set -uo pipefail
log=${DOCKERD_LOG:-/tmp/skycell-dockerd.log}
answers() { timeout 20 docker info >/dev/null 2>&1; }
if command -v docker >/dev/null && answers; then
    echo "docker engine: already running ($(docker info --format '{{.ServerVersion}}' 2>/dev/null))"
    exit 0
fi
if [ "$(id -u)" != 0 ]; then
    echo "docker engine: none running, and starting one needs root"
    exit 1
fi
missing=()
command -v dockerd >/dev/null || missing+=(docker.io)
command -v docker-compose >/dev/null || docker compose version >/dev/null 2>&1 || missing+=(docker-compose)
command -v debootstrap >/dev/null || missing+=(debootstrap)
if [ ${#missing[@]} -gt 0 ]; then
    if ! (apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q \
            "${missing[@]}") >/tmp/skycell-docker-apt.log 2>&1; then
        echo "docker engine: apt-get install ${missing[*]} failed: $(tail -n1 /tmp/skycell-docker-apt.log)"
        exit 1
    fi
fi
command -v dockerd >/dev/null || { echo "docker engine: no dockerd after installing docker.io"; exit 1; }
nohup dockerd >"$log" 2>&1 &
for _ in $(seq 60); do
    if answers; then
        echo "docker engine: started dockerd (pid $!, log $log)"
        exit 0
    fi
    if ! kill -0 $! 2>/dev/null; then
        echo "docker engine: dockerd exited: $(grep -m1 -iE 'fail|error' "$log" || tail -n1 "$log")"
        exit 1
    fi
    sleep 1
done
echo "docker engine: dockerd did not answer within 60 s (log $log)"
exit 1
