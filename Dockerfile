# skycell: CPU-only image for the hub and the agents (compose.yaml runs both from it).
#
#   docker build -t skycell:latest .                        # python:3.11-slim, torch from the PyTorch CPU index
#
# With no registry and no index (README, Containers: "Air-gapped build"): any Debian-like base
# image with python3 (3.11), python3-venv and useradd, and a folder of wheels in the build
# context filled beforehand with `pip download`; nothing is fetched during the build:
#
#   docker build --network none --build-arg BASE_IMAGE=my-base:bookworm \
#       --build-arg WHEELS=wheels -t skycell:latest .
#
# The build happens in a stage of its own: the final image holds the base, one venv with
# skycell and its dependencies (the shipped checkpoints inside the package) and a user, never
# the sources, the wheels nor pip's cache.
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build
# torch pinned, from the PyTorch CPU index by default: the default index would pull a CUDA
# build of several GB. WHEELS, a folder of the build context: install from it alone.
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG WHEELS=
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
COPY . /src
RUN set -eu; python3 -m venv /opt/skycell; pip=/opt/skycell/bin/pip; \
    if [ -n "$WHEELS" ]; then \
        test -d "/src/$WHEELS" || { echo "WHEELS=$WHEELS: no such folder in the build context" >&2; exit 1; }; \
        $pip install --no-index --find-links "/src/$WHEELS" "torch==2.13.0"; \
        $pip install --no-index --find-links "/src/$WHEELS" /src; \
    else \
        $pip install "torch==2.13.0" --index-url "$TORCH_INDEX"; \
        $pip install /src; \
    fi; \
    /opt/skycell/bin/skycell --help >/dev/null

FROM ${BASE_IMAGE}
ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PATH=/opt/skycell/bin:$PATH
COPY --from=build /opt/skycell /opt/skycell
# /data: the hub's recordings and summaries (compose mounts the `runs` volume there). No VOLUME
# line: it would give every container (each agent too) an anonymous volume left behind on
# `docker compose down`.
RUN useradd --create-home --uid 1000 skycell && mkdir -p /data && chown skycell /data
USER skycell
WORKDIR /home/skycell
EXPOSE 7447

# SIGTERM: the hub closes its MCAP file and ends the run; agents report and leave.
STOPSIGNAL SIGTERM
ENTRYPOINT ["skycell"]
CMD ["--help"]
