"""The shipped scenario files (TOML), installed as package data so that `--scenario NAME`
works from an installed copy (the Docker image) as well as from a clone."""
