# skycell as containers: one router-mode hub (a Python Zenoh session, no zenohd) and N agents
# that connect only to it.
#
#   docker compose up --build                      # 8 agents (SKYCELL_AGENTS must match)
#   SKYCELL_AGENTS=12 docker compose up --scale agent=12
#
# Summaries and MCAP logs land in the `runs` volume (/data in the hub). `docker compose down`
# sends SIGTERM: the hub closes its MCAP file and tells the agents to leave; agents send the
# hub their ledgers and leave.
name: skycell

x-image: &image
  image: skycell:latest
  init: true
  stop_signal: SIGTERM
  stop_grace_period: 10s
  environment:
    PYTHONUNBUFFERED: "1"

services:
  hub:
    <<: *image
    build:
      context: .
      dockerfile: Dockerfile
    command:
      - hub
      - --mode
      - router
      - --listen
      - tcp/0.0.0.0:7447
      - --agents
      - "${SKYCELL_AGENTS:-8}"
      - --method
      - "${SKYCELL_METHOD:-cmad}"
      - --scenario
      - "${SKYCELL_SCENARIO:-paper-gmm}"
      - --episodes
      - "${SKYCELL_EPISODES:-1}"
      - --summary-json
      - /data/summary.json
      - --log
      - /data/run.mcap
      - --verbose
    volumes:
      - runs:/data
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 1)"]
      interval: 2s
      timeout: 2s
      retries: 30
      start_period: 5s
    restart: "no"

  agent:
    <<: *image
    command:
      - agent
      - --mode
      - client
      - --connect
      - tcp/hub:7447
      - --listen
      - none
      - --method
      - "${SKYCELL_METHOD:-cmad}"
      - --join-timeout
      - "120"
      - --id-file
      - /tmp/skycell-agent.id
      - --health-file
      - /tmp/skycell-agent.ready
    depends_on:
      hub:
        condition: service_healthy
    deploy:
      replicas: 8
    healthcheck:
      test: ["CMD", "test", "-f", "/tmp/skycell-agent.ready"]
      interval: 2s
      timeout: 2s
      retries: 60
      start_period: 5s
    # a crashed agent comes back and asks for its old id (--id-file); the hub gives it back
    restart: "on-failure:3"

volumes:
  runs:
