"""`python -m skycell.hub.recording --writer`: the writer process (hub/recording/sinks.py).
A module of its own so that running it does not import process.py twice (as __main__ and as
itself)."""

import sys

from skycell.hub.recording.sinks import writer_main

if sys.argv[1:] == ["--writer"]:
    sys.exit(writer_main())
sys.exit("usage: python -m skycell.hub.recording --writer (started by Recorder, not by hand)")
