"""Output folders and files, and the one-line messages about them: a folder is
checked before any work, a file is written under a temporary name and renamed,
so a crash or a full disk never leaves a half-written file under the final
name, and a file that could not be written is one line naming it.

Here, below hil/ and hvsc/, so that every writer of the project shares it:
the command line (hvsc.outputs re-exports it), the device files
(``python -m hil.device_files``) and the real-time drive process's log.
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path


class OutputError(OSError):
    """An output folder or file cannot be written; the message says which and why."""


class WriteError(OutputError):
    """A file could not be written during a run (a full disk, a file-size limit): the
    run failed (exit 1), not its input; the message names the file (``path``)."""

    def __init__(self, message: str, path: Path | None = None) -> None:
        super().__init__(message)
        self.path = path


_LINE_BREAKS = str.maketrans(
    {c: c.encode("unicode_escape").decode() for c in "\n\r\v\f\x1c\x1d\x1e\x85\u2028\u2029"}
)
"""What str.splitlines breaks at, as escapes: a file name or a value with a
newline in it still gives one line (as repr would show it)."""


def error_line(prog: str, message: str) -> str:
    """The one form of every error the project prints: argparse's own
    ``PROG: error: MESSAGE``, PROG the command that met it (``hvsc run``,
    ``hvsc fmu export``, ``python -m hil.device_files``), so an error of a
    command's input, its run and its usage read alike; one line, whatever
    the message holds."""
    return f"{prog}: error: {message.translate(_LINE_BREAKS)}"


def print_error(prog: str, message: str) -> None:
    """:func:`error_line` on stderr."""
    print(error_line(prog, message), file=sys.stderr)


def print_warning(prog: str, message: str) -> None:
    """``PROG: warning: MESSAGE`` on stderr, one line (the run goes on)."""
    print(f"{prog}: warning: {message.translate(_LINE_BREAKS)}", file=sys.stderr)


def prepare_out(out: Path | str, flag: str = "--out") -> Path:
    """Create the output folder (and parents) and check that files can be
    written in it; raises OutputError naming the folder and the reason."""
    text = str(out)
    if not text.strip():
        raise OutputError(f"{flag} is empty: give an output folder")
    if "\0" in text:
        raise OutputError(f"{flag} {text!r} contains a NUL byte")
    p = Path(text)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{flag} {p} is a file, not a folder")
    try:
        p.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".hvsc-write-test-", dir=p)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise OutputError(f"{flag} {p}: cannot write there ({exc.strerror or exc})") from None
    return p


def write_atomic(path: Path, write: Callable[[Path], object]) -> None:
    """Call ``write(tmp)`` for a temporary name beside ``path``, then rename it
    over ``path``: readers see the old file or the complete new one."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise cannot_write(path, exc) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def cannot_write(path: Path, exc: OSError) -> WriteError:
    """The WriteError of an OSError met writing ``path`` (a full disk, a file-size
    limit, a folder gone read-only): one line naming the file."""
    if isinstance(exc, WriteError) and exc.path == path:
        return exc  # said already
    # the system's words for the errno (pyarrow's own strerror is a paragraph)
    why = os.strerror(exc.errno) if exc.errno else (exc.strerror or str(exc))
    return WriteError(f"{path}: cannot write ({why})", path)


def copy_atomic(source: Path, path: Path) -> None:
    """Copy ``source`` to ``path`` as write_atomic writes (a WriteError naming ``path``)."""
    import shutil

    write_atomic(path, lambda tmp: shutil.copyfile(source, tmp))


def write_text_atomic(path: Path, text: str) -> None:
    def write(tmp: Path) -> None:
        tmp.write_text(text)

    write_atomic(path, write)


def write_bytes_atomic(path: Path, data: bytes) -> None:
    def write(tmp: Path) -> None:
        tmp.write_bytes(data)

    write_atomic(path, write)


_CANNOT_WRITE = re.compile(r": cannot write \(([^)]*)\)(?:; )?(.*)$")


def one_line(*errors: object) -> str:
    """Errors met one after the other as one line, each said once: the first
    in full; later files that could not be written for the same reason only
    by name ("; nor b.json, c.md"), since a full disk fails all after it."""
    parts: list[str] = []
    nor: list[str] = []
    reason = None  # of the last file that could not be written
    for err in errors:
        text = "" if err is None else str(err)
        if not text:
            continue
        path = getattr(err, "path", None)
        m = _CANNOT_WRITE.search(text) if path is not None else None
        if path is not None and m and m[1] == reason:
            if not nor:
                parts.append("")  # where the names go
            nor.append(path.name)
            parts[-1] = "nor " + ", ".join(nor)
            text = m[2]  # what the error adds beyond its file (the report's note)
            if not text:
                continue
        else:
            reason = m[1] if m else None
        nor = []
        if text not in parts:
            parts.append(text)
    return "; ".join(parts)
