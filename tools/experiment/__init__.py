"""Experiment campaigns: the spec of a study's cells, the runner (local processes or Ray), the
cell files and their hashes, the statistics, the claims and the report."""
