# skycell as containers: one router-mode hub (a Python Zenoh session, no zenohd) and 8 agents
# that connect only to it, over mutual TLS with the swarm's access control (docs/ZENOH.md,
# "Security"). Make the credentials first; each container gets only its own key:
#
#   skycell credentials init credentials --agents 8    # or SKYCELL_CREDENTIALS=DIR
#   docker compose up --build
#
# An agent's id is the one its certificate names (agent-J), so every agent is a service of its
# own with its own secrets (replicas of one service would share one key). For N agents: make
# credentials with --agents N, set SKYCELL_AGENTS=N, and give agent-8 ... agent-(N-1) four
# lines each, like agent-7's. SKYCELL_AGENT_ID is the id the service is for: an agent whose
# certificate names another refuses to start. The key files must be readable by uid 1000 (the image's user).
#
# The agents fly the trained agents the image carries (checkpoints/paper-gmm/<reward>/<method>,
# each agent picks its own once the hub's Welcome shows the run fits them: SKYCELL_METHOD=cmad,
# mad or maddpg with 8 agents on paper-gmm; SKYCELL_REWARD=ee, the default, or paper picks the
# set: the rewards aligned with energy efficiency or the paper's own); any other run flies
# untrained networks, and the agents' logs say which. SKYCELL_METHOD=hover, spread or random
# fly the reference policies.
#
# Summaries and MCAP logs land in the `runs` volume (/data in the hub; no other container has
# a volume). `docker compose down` sends SIGTERM: the hub closes its MCAP file and tells the
# agents to leave; agents send the hub their ledgers and leave.
#
# No top-level `name:` (Compose 1.x refuses it): the project is the folder's name, or
# `-p NAME` / COMPOSE_PROJECT_NAME. The file works with `docker compose` (v2) and
# `docker-compose` 1.29. SKYCELL_IMAGE names the image (default skycell:latest);
# SKYCELL_BASE_IMAGE and SKYCELL_WHEELS are the Dockerfile's BASE_IMAGE and WHEELS for
# `--build` (README, Containers: "Air-gapped build").

x-image: &image
  image: "${SKYCELL_IMAGE:-skycell:latest}"
  init: true
  stop_signal: SIGTERM
  stop_grace_period: 10s

x-agent: &agent
  <<: *image
  command:
    - agent
    - --mode
    - client
    - --connect
    - tls/hub:7447
    - --listen
    - none
    - --method
    - "${SKYCELL_METHOD:-cmad}"
    - --reward
    - "${SKYCELL_REWARD:-ee}"
    - --join-timeout
    - "${SKYCELL_JOIN_TIMEOUT:-30}"
    - --ca
    - /run/secrets/ca.pem
    - --cert
    - /run/secrets/agent.pem
    - --key
    - /run/secrets/agent.key
    - --health-file
    - /tmp/skycell-agent.ready
  depends_on:
    hub:
      condition: service_healthy
  healthcheck:
    test: ["CMD", "test", "-f", "/tmp/skycell-agent.ready"]
    interval: 2s
    timeout: 2s
    retries: 60
    start_period: 5s
  # a crashed agent comes back with the same certificate and gets its id back from the hub
  # (`docker kill` is a manual stop, which no restart policy restarts)
  restart: "on-failure:3"

services:
  hub:
    <<: *image
    build:
      context: .
      dockerfile: Dockerfile
      args:
        BASE_IMAGE: "${SKYCELL_BASE_IMAGE:-python:3.11-slim}"
        WHEELS: "${SKYCELL_WHEELS:-}"
    command:
      - hub
      - --mode
      - router
      - --listen
      - tls/0.0.0.0:7447
      - --ca
      - /run/secrets/ca.pem
      - --cert
      - /run/secrets/hub.pem
      - --key
      - /run/secrets/hub.key
      - --agents
      - "${SKYCELL_AGENTS:-8}"
      - --method
      - "${SKYCELL_METHOD:-cmad}"
      - --reward
      - "${SKYCELL_REWARD:-ee}"
      - --scenario
      - "${SKYCELL_SCENARIO:-paper-gmm}"
      - --episodes
      - "${SKYCELL_EPISODES:-1}"
      - --summary-json
      - /data/summary.json
      # how long the hub waits for every agent to be ready: 8 containers loading torch at
      # once on a small machine take a while
      - --set
      - "swarm.join_timeout_s=${SKYCELL_HUB_WAIT_S:-300}"
      - --log
      - /data/run.mcap
      - --verbose
    volumes:
      - runs:/data
    secrets:
      - {source: ca, target: ca.pem}
      - {source: hub-cert, target: hub.pem}
      - {source: hub-key, target: hub.key}
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 1)"]
      interval: 2s
      timeout: 2s
      retries: 30
      start_period: 5s
    restart: "no"

  agent-0:
    <<: *agent
    environment: {SKYCELL_AGENT_ID: "0"}
    secrets: [{source: ca, target: ca.pem}, {source: agent-0-cert, target: agent.pem},
              {source: agent-0-key, target: agent.key}]
  agent-1:
    <<: *agent
    environment: {SKYCELL_AGENT_ID: "1"}
    secrets: [{source: ca, target: ca.pem}, {source: agent-1-cert, target: agent.pem},
              {source: agent-1-key, target: agent.key}]
  agent-2:
    <<: *agent
    environment: {SKYCELL_AGENT_ID: "2"}
    secrets: [{source: ca, target: ca.pem}, {source: agent-2-cert, target: agent.pem},
              {source: agent-2-key, target: agent.key}]
  agent-3:
    <<: *agent
    environment: {SKYCELL_AGENT_ID: "3"}
    secrets: [{source: ca, target: ca.pem}, {source: agent-3-cert, target: agent.pem},
              {source: agent-3-key, target: agent.key}]
  agent-4:
    <<: *agent
    environment: {SKYCELL_AGENT_ID: "4"}
    secrets: [{source: ca, target: ca.pem}, {source: agent-4-cert, target: agent.pem},
              {source: agent-4-key, target: agent.key}]
  agent-5:
    <<: *agent
    environment: {SKYCELL_AGENT_ID: "5"}
    secrets: [{source: ca, target: ca.pem}, {source: agent-5-cert, target: agent.pem},
              {source: agent-5-key, target: agent.key}]
  agent-6:
    <<: *agent
    environment: {SKYCELL_AGENT_ID: "6"}
    secrets: [{source: ca, target: ca.pem}, {source: agent-6-cert, target: agent.pem},
              {source: agent-6-key, target: agent.key}]
  agent-7:
    <<: *agent
    environment: {SKYCELL_AGENT_ID: "7"}
    secrets: [{source: ca, target: ca.pem}, {source: agent-7-cert, target: agent.pem},
              {source: agent-7-key, target: agent.key}]

volumes:
  runs:

# the files `skycell credentials init` writes (tools/swarm/credentials.py)
secrets:
  ca: {file: "${SKYCELL_CREDENTIALS:-./credentials}/ca.pem"}
  hub-cert: {file: "${SKYCELL_CREDENTIALS:-./credentials}/hub.pem"}
  hub-key: {file: "${SKYCELL_CREDENTIALS:-./credentials}/hub.key"}
  agent-0-cert: {file: "${SKYCELL_CREDENTIALS:-./credentials}/agent-0.pem"}
  agent-0-key: {file: "${SKYCELL_CREDENTIALS:-./credentials}/agent-0.key"}
  agent-1-cert: {file: "${SKYCELL_CREDENTIALS:-./credentials}/agent-1.pem"}
  agent-1-key: {file: "${SKYCELL_CREDENTIALS:-./credentials}/agent-1.key"}
  agent-2-cert: {file: "${SKYCELL_CREDENTIALS:-./credentials}/agent-2.pem"}
  agent-2-key: {file: "${SKYCELL_CREDENTIALS:-./credentials}/agent-2.key"}
  agent-3-cert: {file: "${SKYCELL_CREDENTIALS:-./credentials}/agent-3.pem"}
  agent-3-key: {file: "${SKYCELL_CREDENTIALS:-./credentials}/agent-3.key"}
  agent-4-cert: {file: "${SKYCELL_CREDENTIALS:-./credentials}/agent-4.pem"}
  agent-4-key: {file: "${SKYCELL_CREDENTIALS:-./credentials}/agent-4.key"}
  agent-5-cert: {file: "${SKYCELL_CREDENTIALS:-./credentials}/agent-5.pem"}
  agent-5-key: {file: "${SKYCELL_CREDENTIALS:-./credentials}/agent-5.key"}
  agent-6-cert: {file: "${SKYCELL_CREDENTIALS:-./credentials}/agent-6.pem"}
  agent-6-key: {file: "${SKYCELL_CREDENTIALS:-./credentials}/agent-6.key"}
  agent-7-cert: {file: "${SKYCELL_CREDENTIALS:-./credentials}/agent-7.pem"}
  agent-7-key: {file: "${SKYCELL_CREDENTIALS:-./credentials}/agent-7.key"}
