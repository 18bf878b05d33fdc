"""The shipped experiment files (TOML) and their shared schedules, installed as package data so
that `skycell experiment NAME` finds them from an installed copy as well as from a clone."""
