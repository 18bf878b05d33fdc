"""Reading what a run recorded: the MCAP reader, the Rerun replay and the control-overhead
report."""
