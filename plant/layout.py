"""Named layouts of the flat float64 arrays the compiled kernels share.

The kernels pass their parameters and states as flat arrays (numba compiles
them best that way). Each array's layout is declared once, as a
``typing.NamedTuple`` whose fields are the array's fields in order, each
with its size, unit and meaning::

    class GainFields(NamedTuple):
        lambda_: int = entries(3, "1/s", "sliding-surface slope per axis")
        period: int = entries(1, "s", "control period")

    GAINS = Layout(GainFields)
    G = GAINS.at          # GainFields(lambda_=0, period=3): the offsets
    N_GAINS = GAINS.size  # 4

A kernel reads ``gains[G.period]`` or ``gains[G.lambda_ + k]``; a packer
writes ``GAINS.pack(lambda_=..., period=...)`` (every field by name, or an
error naming it); Python code slices a vector or a log's rows by name,
``rows.x[:, STATE.slice("pa")]``. Appending or inserting a field moves every later offset
with it, so no index is written by hand and none twice.

Why a NamedTuple: numba freezes a module-level tuple as a compile-time
constant, and ``G.period`` on it compiles to the same machine code as the
literal ``3`` (checked: identical assembly), so the kernels keep their speed;
mypy knows every field's name, so a misspelt one is a type error, not a
wrong number.
"""

from __future__ import annotations

from typing import Any, Generic, TypeVar, cast

import numpy as np
from numpy.typing import ArrayLike

from plant.types import F64

T = TypeVar("T", bound=tuple[int, ...])


class Size(int):
    """A field's length (entries), with its unit and meaning: an int, so that it
    can be a NamedTuple field's default (see :func:`entries`)."""

    unit: str
    doc: str

    def __new__(cls, size: int, unit: str = "", doc: str = "") -> Size:
        self = super().__new__(cls, size)
        self.unit, self.doc = unit, doc
        return self


def entries(size: int = 1, unit: str = "", doc: str = "") -> int:
    """Declare one field of a layout: ``size`` entries in ``unit``, meaning ``doc``."""
    if size < 1:
        raise ValueError(f"a layout field needs at least one entry, got size {size}")
    return Size(size, unit, doc)


class Layout(Generic[T]):
    """The offsets, size, slices, packer and table of one flat array.

    Parameters
    ----------
    fields
        A NamedTuple class; each field's default is its :func:`entries` (size,
        unit, meaning), in array order.

    Attributes
    ----------
    at
        The fields' offsets, an instance of ``fields`` (for the kernels).
    size
        Total length of the array (entries).
    """

    def __init__(self, fields: type[T]) -> None:
        declared: Any = fields  # a NamedTuple class (mypy knows T's fields, not _fields)
        names: tuple[str, ...] = declared._fields
        defaults: dict[str, Any] = declared._field_defaults
        sizes: list[Size] = []
        for name in names:
            size = defaults.get(name)
            if not isinstance(size, Size):
                raise TypeError(f"{fields.__name__}.{name}: declare its size with entries(...)")
            sizes.append(size)
        offsets = [0]
        for size in sizes:
            offsets.append(offsets[-1] + int(size))
        self.title = fields.__name__
        self.doc = " ".join((fields.__doc__ or "").split())
        self.names = names
        self.sizes = tuple(int(s) for s in sizes)
        self.units = tuple(s.unit for s in sizes)
        self.docs = tuple(s.doc for s in sizes)
        self.offsets = tuple(offsets[:-1])
        self.size = offsets[-1]
        self.at: T = cast(T, declared(*self.offsets))
        self._slices = {
            n: slice(o, o + z) for n, o, z in zip(names, self.offsets, self.sizes, strict=True)
        }

    def slice(self, name: str, last: str | None = None) -> slice:
        """The entries of field ``name``, or of the fields ``name`` .. ``last``
        (in array order, both included): ``x[..., STATE.slice("pa", "pb")]``
        is every chamber pressure of a state (or of each row of states).

        Raises
        ------
        KeyError
            An unknown field (named in the message), or ``last`` before ``name``.
        """
        if last is None and name in self._slices:
            return self._slices[name]
        i = self._index(name)
        j = i if last is None else self._index(last)
        if j < i:
            raise KeyError(f"{self.title}: field {last!r} comes before {name!r}")
        return slice(self.offsets[i], self.offsets[j] + self.sizes[j])

    def _index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"{self.title} has no field {name!r}") from None

    def pack(self, **values: ArrayLike) -> F64:
        """A new array (size,) with every field set by name.

        Raises
        ------
        KeyError
            A field is missing or unknown (named in the message).
        ValueError
            A value has the wrong number of entries.
        """
        unknown = sorted(set(values) - set(self.names))
        missing = [n for n in self.names if n not in values]
        if unknown or missing:
            raise KeyError(f"{self.title}.pack: missing {missing}, unknown {unknown}")
        out = np.zeros(self.size)
        for name, offset, size in zip(self.names, self.offsets, self.sizes, strict=True):
            v = np.asarray(values[name], dtype=np.float64).ravel()
            if v.size != size:
                raise ValueError(f"{self.title}.{name} takes {size} entries, got {v.size}")
            out[offset : offset + size] = v
        return out

    def unpack(self, array: ArrayLike) -> dict[str, float | F64]:
        """Each field of ``array`` (size,) by name: a float, or a copy (size,) of a vector."""
        a = np.asarray(array, dtype=np.float64)
        if a.shape != (self.size,):
            raise ValueError(f"{self.title} is ({self.size},), got an array {a.shape}")
        out: dict[str, float | F64] = {}
        for name, offset, size in zip(self.names, self.offsets, self.sizes, strict=True):
            out[name] = float(a[offset]) if size == 1 else a[offset : offset + size].copy()
        return out

    def table(self) -> str:
        """The layout as a Markdown table: offset, field, size, unit, meaning."""
        rows = [
            f"| {o} | `{n}` | {s} | {u} | {d} |"
            for o, n, s, u, d in zip(
                self.offsets, self.names, self.sizes, self.units, self.docs, strict=True
            )
        ]
        head = ["| offset | field | size | unit | meaning |", "|---:|---|---:|---|---|"]
        return "\n".join([*head, *rows])
