# skycell: CPU-only image for the hub and the agents (compose.yaml runs both from it).
FROM python:3.11-slim

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1

# torch first, pinned, from the PyTorch CPU index: the default index would pull a CUDA build
# of several GB.
RUN pip install "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu

WORKDIR /app
COPY . /app
RUN pip install . && useradd --create-home --uid 1000 skycell && mkdir -p /data \
    && chown skycell /data
USER skycell
VOLUME ["/data"]
EXPOSE 7447

# SIGTERM: the hub closes its MCAP file and ends the run; agents report and leave.
STOPSIGNAL SIGTERM
ENTRYPOINT ["skycell"]
CMD ["--help"]
