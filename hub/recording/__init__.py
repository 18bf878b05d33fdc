"""The hub's MCAP recording of a run: `Recorder` queues in the hub's thread, a writer process
writes through mcap's Writer. The file's contract (topics, schemas, version) is
protocol/recording.py; docs/RECORDING.md describes it.

    recorder.py  the Recorder facade the hub calls (queues, shared-memory step buffers)
    process.py   where chunks go: the writer process (default) or the hub's thread
    writer.py    the MCAP file (mcap.writer.Writer), one chunk per hand-over
    records.py   /world, /metrics (the world's own metrics) and /telemetry payloads
    layout.py    fixed-layout msgpack, a chunk of records packed by numpy
    viz.py       the world as Foxglove protobuf (/viz/...), for viewers without skycell
    identity.py  the run's identity (metadata record skycell.run)
"""

from skycell.hub.recording.identity import run_identity
from skycell.hub.recording.recorder import Recorder

__all__ = ["Recorder", "run_identity"]
