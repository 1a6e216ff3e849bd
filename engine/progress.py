"""Progress display: silent for quick jobs, a bar once a job takes > 1 s."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")


def progress(items: Iterable[T], total: int | None = None, desc: str = "") -> Iterator[T]:
    """Wrap ``items`` in a progress bar that appears only after one second."""
    yield from tqdm(items, total=total, desc=desc, delay=1.0, file=sys.stderr, leave=False)


def progress_bar(total: int, desc: str = "") -> tqdm:  # type: ignore[type-arg,unused-ignore]
    """A bar to ``update(n)`` by hand that appears only after one second."""
    return tqdm(total=total, desc=desc, delay=1.0, file=sys.stderr, leave=False)
