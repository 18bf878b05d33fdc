#!/usr/bin/env bash
# A stand-in for python:3.11-slim made only of Debian's packages, for machines that reach no
# image registry: debootstrap (minbase) with Debian's python3 and a venv at /opt/python whose
# python and pip come first on PATH, imported as one layer. It carries nothing of the machine
# that made it: no pip configuration, no CA bundle but Debian's, no wheels.
#   .ci/docker-base.sh [IMAGE]        (default skycell-base:bookworm; no-op when it exists)
set -euo pipefail
image=${1:-skycell-base:bookworm}
if docker image inspect "$image" >/dev/null 2>&1; then
    echo "base image $image: present"
    exit 0
fi
command -v debootstrap >/dev/null || { echo "base image: debootstrap is not installed" >&2; exit 1; }
# the Debian archive apt uses here (deb822 or one-line sources), so no host is named in this file
mirror=$(sed -n 's/^URIs: *\([^ ]*\).*/\1/p' /etc/apt/sources.list.d/*.sources 2>/dev/null \
    | grep -v security | head -n1 || true)
if [ -z "$mirror" ]; then
    mirror=$(awk '$1 == "deb" && $2 !~ /security/ {print $2; exit}' /etc/apt/sources.list 2>/dev/null || true)
fi
root=$(mktemp -d /tmp/skycell-base.XXXXXX)
trap 'rm -rf "$root"' EXIT
echo "base image $image: debootstrap bookworm from ${mirror:-the default mirror}"
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
    bookworm "$root" ${mirror:+"$mirror"} >"$root.log" 2>&1 \
    || { tail -n 20 "$root.log" >&2; exit 1; }
chroot "$root" python3 -m venv /opt/python
chroot "$root" /opt/python/bin/python -m pip --version >/dev/null
# what python:3.11-slim has: `python` and `pip` on PATH
rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/* "$root"/tmp/*
tar -C "$root" -c . | docker import \
    --change 'ENV PATH=/opt/python/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'ENV LANG=C.UTF-8' \
    --change 'CMD ["python3"]' - "$image" >/dev/null
rm -f "$root.log"
echo "base image $image: built"
