"""Where the hub's chunks go: a writer process of their own (the default) or the hub's thread.

Why a process: building a chunk is Python and holds the GIL; a writer thread taking it in turns
with the swarm cost the swarm more than building in the hub itself. A child process builds,
compresses and writes on the other core while the hub only queues; the world's arrays reach it
through shared memory (two slots: the writer reads one while the hub fills the other), the
queued entries as one pickled frame per chunk on a pipe.

Crash safety: the writer ignores SIGINT and SIGTERM (the hub closes it). If the hub dies
without closing it (SIGKILL), the writer sees its input end, records a `hub_lost` event and
finishes the file, so every chunk handed over is in it; killed itself, it leaves a file
readable up to its last chunk (each chunk is flushed as it is written).
"""

from __future__ import annotations

import mmap
import os
import pickle
import signal
import struct
import subprocess
import sys
import tempfile
import time
import traceback
from typing import Any

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: the pipe keeps its default size
    fcntl = None

from skycell.hub.recording.writer import RunFile, arena_size, slot_views


def _frame(obj: Any) -> bytes:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    return struct.pack("<Q", len(data)) + data


def _read_frame(f: Any) -> Any:
    """The next pickled frame from the binary stream `f`; None at its end (or a frame cut off
    by a writer that was killed)."""
    head = f.read(8)
    if len(head) < 8:
        return None
    (n,) = struct.unpack("<Q", head)
    data = f.read(n)
    if len(data) < n:
        return None
    return pickle.loads(data)


class InlineSink:
    """The file written in the hub's own thread, each chunk as it is handed over."""

    def __init__(self, init: dict[str, Any]):
        self.file = RunFile(**init)

    def arena(self, fields: list[tuple[str, str, tuple[int, ...]]]) -> list[dict]:
        return self.file.arena(fields, bytearray(arena_size(fields)))

    def wait_free(self, slot: int) -> None:
        pass

    def send(self, job: tuple) -> None:
        self.file.write_chunk(job)

    def sync(self) -> None:
        pass

    def counts(self) -> dict[str, int]:
        return self.file.counts()

    def finish(self) -> float:
        self.file.finish()
        return 0.0  # its work was the hub's own, inside the recorder's calls

    def abandon(self) -> None:
        self.file.abandon()


class ProcessSink:
    """The file written by a child process (`python -m skycell.hub.recording --writer`):
    building, compressing and writing a chunk then cost the hub nothing but pickling it onto
    a pipe, and take no GIL from the swarm. The child ignores SIGINT and SIGTERM (the hub
    closes it), and if the hub dies without closing it (SIGKILL), it sees its input end,
    records a `hub_lost` event and finishes the file: every chunk the hub had handed over is
    in it. Killed itself, it leaves a file readable up to its last chunk."""

    def __init__(self, init: dict[str, Any]):
        self.path = init["path"]
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "skycell.hub.recording", "--writer"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            close_fds=True,
        )
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self._w, self._r = self.proc.stdin, self.proc.stdout
        if hasattr(fcntl, "F_SETPIPE_SZ"):  # Linux
            try:  # a chunk's worth in one write, where the kernel allows it
                fcntl.fcntl(self._w.fileno(), fcntl.F_SETPIPE_SZ, 1 << 20)
            except OSError:
                pass
        self._put(init)
        self._busy_slots: set[int] = set()
        self._mem: Any = None

    def arena(self, fields: list[tuple[str, str, tuple[int, ...]]]) -> list[dict]:
        """The two slots in shared memory: a file in /dev/shm (else the temp directory) that
        both processes map, removed once the writer has mapped it."""
        self.wait_free(0)
        self.wait_free(1)
        size = arena_size(fields)
        shm = "/dev/shm" if os.path.isdir("/dev/shm") else None
        fd, name = tempfile.mkstemp(prefix="skycell-recorder-", dir=shm)
        try:
            os.ftruncate(fd, size)
            mem = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        mem.write(bytes(size))  # every page in place now, not on a step's first touch
        try:
            self._ask("arena", name, fields)
        finally:
            os.unlink(name)
        self._mem = mem  # the previous arena is unmapped once nothing refers to it
        return slot_views(fields, mem)

    def wait_free(self, slot: int) -> None:
        """Until the writer is done with `slot` (its chunk built): normally at once."""
        while slot in self._busy_slots:
            self._reply()

    def _reply(self) -> Any:
        """The writer's next frame; a slot it has finished with is noted as free."""
        reply = _read_frame(self._r)
        if reply is None:
            raise OSError(f"recorder: the writer of {self.path} is gone ({self._status()})")
        if reply[0] == "free":
            self._busy_slots.discard(reply[1])
        return reply

    def _put(self, obj: Any) -> None:
        try:
            self._w.write(_frame(obj))
            self._w.flush()
        except (BrokenPipeError, OSError) as exc:
            gone = f"recorder: the writer of {self.path} is gone ({self._status()})"
            raise OSError(gone) from exc

    def _status(self) -> str:
        rc = self.proc.poll()
        return "still running" if rc is None else f"exit status {rc}"

    def _ask(self, kind: str, *args: Any) -> Any:
        self._put((kind, *args))
        reply = self._reply()
        while reply[0] == "free":
            reply = self._reply()
        if reply[0] == "error":
            raise OSError(f"recorder: writing {self.path} failed:\n{reply[1]}")
        return reply[1]

    def send(self, job: tuple) -> None:
        if job[1] is not None:
            self._busy_slots.add(job[1][0])
        self._put(("chunk", job))

    def sync(self) -> None:
        self._ask("sync")

    def counts(self) -> dict[str, int]:
        return self._ask("counts")

    def finish(self) -> float:
        """Finish the file; the writer's CPU seconds (start-up aside)."""
        try:
            return float(self._ask("finish"))
        finally:
            self._close()

    def abandon(self) -> None:
        """Stop without a footer (closing after a failure): the writer is told nothing more
        and its input is closed, so it finishes what it was sent."""
        self._close()

    def _close(self) -> None:
        for f in (self._w, self._r):
            try:
                f.close()
            except OSError:
                pass
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def writer_main() -> int:
    """The writer process: frames from stdin (the file's init, then chunks and requests),
    replies on stdout."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)
    rin, out = sys.stdin.buffer, sys.stdout.buffer
    init = _read_frame(rin)
    if init is None:
        return 1
    f = RunFile(**init)
    error: str | None = None
    cpu0 = time.process_time()  # the writer's own work, its start-up (imports) left out

    hub_gone = False

    def reply(obj: Any) -> None:
        # A SIGKILLed hub closes the pipe's reading end: a reply then raises BrokenPipeError.
        # The writer must not die of it (the file would stay unfinished): it stops replying
        # and finishes the file when its input ends, as it does for a hub lost between frames.
        nonlocal hub_gone
        if hub_gone:
            return
        try:
            out.write(_frame(obj))
            out.flush()
        except OSError:  # BrokenPipeError included
            hub_gone = True

    while True:
        msg = _read_frame(rin)
        if msg is None:  # the hub is gone without closing the file: finish what it sent
            try:
                f.event("hub_lost", detail="the hub stopped without closing the recording")
                f.finish()
            except Exception:  # noqa: BLE001 - nobody left to tell
                f.abandon()
                return 1
            return 0
        kind = msg[0]
        if kind == "chunk":
            if error is None:
                try:
                    f.write_chunk(msg[1])
                except Exception:  # noqa: BLE001 - reported at the next request
                    error = traceback.format_exc()
            if msg[1][1] is not None:
                reply(("free", msg[1][1][0]))
        elif kind == "arena":
            _, name, fields = msg
            with open(name, "r+b") as fh:
                mem = mmap.mmap(fh.fileno(), arena_size(fields))
            f.arena(fields, mem)
            reply(("ok", None))
        elif kind == "sync":
            reply(("ok", None) if error is None else ("error", error))
        elif kind == "counts":
            reply(("ok", f.counts()))
        elif kind == "finish":
            if error is None:
                try:
                    f.finish()
                except Exception:  # noqa: BLE001 - reported
                    error = traceback.format_exc()
            else:
                f.abandon()
            reply(("ok", time.process_time() - cpu0) if error is None else ("error", error))
            return 0
