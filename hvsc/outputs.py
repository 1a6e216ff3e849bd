"""Output folders and files of the command line: checked before a run starts,
written so that a crash or a full disk never leaves a half-written file under
the final name. The folder check, the atomic writers, their errors and the
one-line form live in engine.outputs (shared with hil/); the argparse types
of the output flags and the plots' writer live here."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from engine.outputs import (
    OutputError,
    WriteError,
    cannot_write,
    copy_atomic,
    error_line,
    one_line,
    prepare_out,
    print_error,
    print_warning,
    write_atomic,
    write_bytes_atomic,
    write_text_atomic,
)

__all__ = [
    "OutputError", "WriteError", "cannot_write", "controller_choice", "copy_atomic",
    "error_line", "one_line", "out_folder", "prepare_out", "print_error", "print_warning",
    "save_png", "write_atomic", "write_bytes_atomic", "write_text_atomic",
]  # fmt: skip


def out_folder(text: str) -> Path:
    """argparse type of ``--out``: an empty value is an error, not the current folder."""
    import argparse

    if not text.strip():
        raise argparse.ArgumentTypeError("empty: give an output folder")
    return Path(text)


def controller_choice(text: str) -> str:
    """argparse type of ``--controller``: vsc, pd, pid or fmu:PATH[,MAPPING] (files exist)."""
    import argparse

    if text in ("vsc", "pd", "pid"):
        return text
    if text.startswith("fmu:"):
        path, _, mapping = text[4:].partition(",")
        for what, p in (("FMU", path), ("mapping file", mapping)):
            if p and not Path(p).is_file():
                raise argparse.ArgumentTypeError(f"{what} {p!r} not found")
        if not path:
            raise argparse.ArgumentTypeError("fmu: needs a path (fmu:controller.fmu)")
        return text
    raise argparse.ArgumentTypeError(f"{text!r}: choose vsc, pd, pid or fmu:PATH")


def save_png(fig: Any, path: Path, dpi: int = 110) -> None:
    """Save a matplotlib figure atomically and close it."""
    import matplotlib.pyplot as plt

    try:
        write_atomic(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png"))
    finally:
        plt.close(fig)
