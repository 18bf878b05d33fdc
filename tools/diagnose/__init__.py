"""Looking inside the world model: the channel map of a placement and the measured facts
docs/MODEL.md quotes."""
