"""The trained agents the project ships: `<scenario>/<reward set>/<method>/` folders of agent
checkpoints with their `shipped.json` (agent/shipped.py reads them, `skycell ship` writes them).
Installed as package data, so an installed copy and the Docker image fly them as a clone does."""
