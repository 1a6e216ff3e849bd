"""Run-log writing in a second process.

Encoding, compressing and writing a cycle's nine messages costs about
25 µs even in bulk (engine.log_encoding, engine.mcap_writer): more than the
compiled loop's cycle itself. A forked writer process does it on the other
core while the simulation goes on: the run sends each block of rows down a
pipe.

If the run process dies, the writer sees the pipe close and finishes the
file properly (with everything it received); if both die, the file still
holds every chunk written so far (see engine.mcap_log).
"""

from __future__ import annotations

import errno
import multiprocessing as mp
import time
import traceback
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from engine.log_encoding import load_kernel
from engine.mcap_log import DeferredMessages, LogBlock, LogMessage, RunLogWriter, message_list
from engine.scene import SceneSpec


class LogWriterError(RuntimeError):
    """The writer process failed; the message says why in one line, the
    writer's traceback is in ``traceback``. ``path`` is the log when the
    failure was the file system's (a full disk, a file-size limit), None else."""

    traceback: str = ""
    path: Path | None = None


_CANNOT_WRITE = "cannot write: "
"""How the writer process reports an OSError of the file system to the run."""
_DISK_ERRNOS = frozenset((errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EROFS, errno.EIO))


def _serve(
    conn: Connection, parent_end: Connection, path: str, chunk_size: int, epoch_ns: int
) -> None:
    # The fork copied the run's end of the pipe too: close it here, or the
    # pipe would never report EOF when the run dies.
    parent_end.close()
    writer = None
    try:
        writer = RunLogWriter(path, chunk_size, epoch_ns)
        while True:
            try:
                item = conn.recv()
            except EOFError:  # the run died: finish what we have
                break
            kind = item[0]
            if kind == "block":
                writer.write_block(item[1], item[2])
            elif kind == "epoch":
                writer.set_epoch(item[1])
            elif kind == "meta":
                writer.add_metadata(item[1], item[2])
            elif kind == "channel":
                writer.add_channel(item[1], item[2])
            elif kind == "scene":
                writer.add_scene(item[1])
            elif kind == "msgs":
                for topic, t, msg in message_list(item[1]):
                    writer.write(topic, t, msg)
            elif kind == "close":
                break
        writer.close()
        conn.send(("ok", None))
    except Exception as exc:  # report it to the run instead of dying silently
        detail = traceback.format_exc()
        summary = f"{type(exc).__name__}: {exc}"
        if isinstance(exc, OSError) and exc.errno in _DISK_ERRNOS:  # say the disk's refusal as such
            summary = f"{_CANNOT_WRITE}{exc.strerror}"
        if writer is not None:
            try:
                writer.close()
            except Exception:  # the disk that failed the write fails the footer too
                pass
        try:
            conn.send(("error", (summary, detail)))
            # Keep reading until the run has seen the error: a writer that quit
            # with the run's blocks unread would reset the pipe and lose the reply.
            while conn.recv()[0] != "close":
                pass
        except (OSError, EOFError):
            pass


class BackgroundRunLog:
    """Same interface as RunLogWriter (add_metadata, add_channel, add_scene,
    write_block, write_messages, close); the work happens in a forked process."""

    def __init__(self, path: str | Path, chunk_size: int = 32768) -> None:
        self.path = Path(path)
        load_kernel()  # the child inherits it compiled (see load_kernel)
        self.epoch_ns = time.time_ns()
        """Wall-clock start of the run: log_time = epoch_ns + t * 1e9."""
        ctx = mp.get_context("fork")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_serve, args=(child, self._conn, str(self.path), chunk_size, self.epoch_ns),
            daemon=True, name="hvsc-log-writer",
        )  # fmt: skip
        self._proc.start()
        child.close()
        self._closed = False

    def _send(self, item: Any) -> None:
        if self._conn.poll():
            self._raise_reply()
        try:
            self._conn.send(item)
        except (BrokenPipeError, OSError):
            self._raise_reply()

    def _raise_reply(self) -> None:
        try:
            status, detail = self._conn.recv()
        except (EOFError, OSError):  # the writer is gone before it could say why
            raise LogWriterError(f"writing {self.path} failed: the writer died") from None
        raise self._error(detail)

    def _error(self, detail: Any) -> LogWriterError:
        summary, trace = detail if isinstance(detail, tuple) else (str(detail), str(detail))
        if summary.startswith(_CANNOT_WRITE):  # one line as every other file that cannot be
            err = LogWriterError(f"{self.path}: cannot write ({summary[len(_CANNOT_WRITE) :]})")
            err.path = self.path
        else:
            err = LogWriterError(f"writing {self.path} failed: {summary}")
        err.traceback = trace
        return err

    def set_epoch(self, epoch_ns: int) -> None:
        """Move t = 0 to ``epoch_ns`` before the first message (RunLogWriter.set_epoch)."""
        self.epoch_ns = int(epoch_ns)
        self._send(("epoch", self.epoch_ns))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._send(("meta", name, data))

    def add_channel(self, topic: str, schema: dict[str, Any]) -> None:
        self._send(("channel", topic, schema))

    def add_scene(self, spec: SceneSpec) -> None:
        """The 3D scene's channels (RunLogWriter.add_scene), built in the writer."""
        self._send(("scene", spec))

    def write_block(
        self, block: LogBlock, extra: list[LogMessage] | DeferredMessages | None = None
    ) -> None:
        """The block and its ``extra`` messages (DeferredMessages are built in
        the writer process: engine.mcap_log.message_list)."""
        self._send(("block", block, extra))

    def write_messages(self, msgs: list[LogMessage] | DeferredMessages) -> None:
        self._send(("msgs", msgs))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._send(("close",))
        except LogWriterError:
            self._proc.join(timeout=30)
            self._conn.close()
            raise
        try:
            status, detail = self._conn.recv()
        except (EOFError, OSError):
            status, detail = "error", "the writer exited without finishing the file"
        self._proc.join(timeout=30)
        self._conn.close()
        if status != "ok":
            raise self._error(detail)

    def __enter__(self) -> BackgroundRunLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
