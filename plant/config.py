"""Strict TOML loading of frozen parameter dataclasses.

Every parameter set of the simulator is a frozen dataclass with defaults.
A TOML file may override any subset of the fields; the loader rejects

* unknown keys (a typo must never silently fall back to a default),
* values of the wrong type (``"0.6"`` for a float, ``1.5`` for an int,
  a list of the wrong length),
* non-physical values, which each dataclass checks in ``__post_init__``
  by raising :class:`ParameterError` naming the field,
* arrays of tables longer than the dataclass's ``MAX_ITEMS`` allows
  (checked before a single entry is built),
* integers whose ``_`` separators do not group thousands (``1_0`` is 10
  to TOML, almost surely not what was meant),

and always names the offending field *and* the file in the message.

Supported field types: ``float`` (TOML int accepted), ``int``, ``bool``,
``str``, ``Literal[...]`` of strings, ``tuple[float, ...]`` /
fixed-length ``tuple[float, float, float]``, ``Optional[X]`` (omitted keys
stay None), nested dataclasses (TOML tables) and ``tuple[Dataclass, ...]``
(TOML arrays of tables).
"""

from __future__ import annotations

import dataclasses
import math
import re
import stat
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


class ParameterError(ValueError):
    """A parameter value is non-physical or inconsistent.

    Raised by dataclass validators; ``field`` is the dotted field name.
    """

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class ConfigError(ValueError):
    """A configuration file is malformed; the message names file and field."""

    def __init__(self, source: str, field: str, message: str) -> None:
        where = f"{source}: {field}" if field else source
        super().__init__(f"{where}: {message}")
        self.source = source
        self.field = field
        self.message = message


def require_positive(field: str, value: float) -> None:
    """Raise :class:`ParameterError` unless ``value`` is finite and > 0."""
    if not (math.isfinite(value) and value > 0.0):
        raise ParameterError(field, f"must be a finite positive number, got {value!r}")


def require_non_negative(field: str, value: float) -> None:
    """Raise :class:`ParameterError` unless ``value`` is finite and >= 0."""
    if not (math.isfinite(value) and value >= 0.0):
        raise ParameterError(field, f"must be a finite non-negative number, got {value!r}")


def require_finite(field: str, value: float) -> None:
    """Raise :class:`ParameterError` unless ``value`` is finite."""
    if not math.isfinite(value):
        raise ParameterError(field, f"must be finite, got {value!r}")


MAX_INPUT_BYTES = 64 * 2**20
"""Largest input file read (scenarios, plant files, trajectories)."""


def read_text(path: str | Path, what: str = "file", limit: int = MAX_INPUT_BYTES) -> str:
    """The UTF-8 text of a regular file of at most ``limit`` bytes (a leading
    byte-order mark is dropped); anything else is a ConfigError that says why.
    A FIFO, a device such as /dev/zero or a folder is refused before it is
    opened, so reading never blocks or fills the memory."""
    name = str(path)
    if "\0" in name:
        raise ConfigError(repr(name), "", f"the {what} path contains a NUL byte")
    p = Path(name)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise ConfigError(name, "", f"{what} not found") from None
    except OSError as exc:
        raise ConfigError(name, "", f"cannot read the {what}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        kind = "a folder" if stat.S_ISDIR(st.st_mode) else "not a regular file"
        raise ConfigError(name, "", f"the {what} is {kind}")
    if st.st_size > limit:
        raise ConfigError(name, "", f"the {what} is {st.st_size} bytes, more than {limit}")
    try:
        with p.open("rb") as fh:
            data = fh.read(limit + 1)
    except OSError as exc:
        raise ConfigError(name, "", f"cannot read the {what}: {exc.strerror}") from None
    if len(data) > limit:
        raise ConfigError(name, "", f"the {what} is more than {limit} bytes")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            name, "", f"not UTF-8 text (byte 0x{data[exc.start]:02X} at offset {exc.start})"
        ) from None


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file, turning I/O and syntax errors into ConfigError."""
    text = read_text(path, "file")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), "", f"invalid TOML: {exc}") from None
    except RecursionError:
        raise ConfigError(str(path), "", "invalid TOML: nested too deeply") from None
    _check_digit_groups(text, str(path))
    return data


_STRING = re.compile(r'"""[\s\S]*?"""|\'\'\'[\s\S]*?\'\'\'|"(?:\\.|[^"\\\n])*"|\'[^\'\n]*\'')
_UNDERSCORED = re.compile(r"(?<![\w.])[+-]?(\d+(?:_\d+)+)")
_THOUSANDS = re.compile(r"\d{1,3}(?:_\d{3})+")


def _check_digit_groups(text: str, source: str) -> None:
    """Refuse ``1_0``-style numbers: TOML reads them as 10, a typo of 1.0 or
    1_000 far more often than meant. Underscores must group thousands."""
    if "_" not in text:
        return
    code = _STRING.sub(lambda m: re.sub(r"[^\n]", " ", m.group()), text)
    for lineno, line in enumerate(code.splitlines(), start=1):
        line = line.split("#", 1)[0]
        if line.lstrip().startswith("["):
            continue  # a table header: its names may hold digits
        for m in _UNDERSCORED.finditer(line.split("=", 1)[-1]):
            if not _THOUSANDS.fullmatch(m.group(1)):
                raise ConfigError(
                    source, f"line {lineno}",
                    f"{m.group(1)} reads as {m.group(1).replace('_', '')}: underscores in a "
                    "number must group thousands (1_000)",
                )  # fmt: skip


def build(cls: type[T], data: Any, source: str, prefix: str = "") -> T:
    """Build dataclass ``cls`` from a parsed mapping, strictly.

    Parameters
    ----------
    cls : dataclass type
    data : mapping parsed from TOML
    source : str
        Name of the file (or other origin) used in error messages.
    prefix : str
        Dotted path of ``data`` inside the file, for error messages.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(source, prefix, f"must be a table, got {_tname(data)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        known = ", ".join(sorted(fields))
        raise ConfigError(source, _join(prefix, unknown[0]), f"unknown key (known keys: {known})")
    kwargs: dict[str, Any] = {}
    limits: dict[str, int] = getattr(cls, "MAX_ITEMS", {})
    for name, f in fields.items():
        dotted = _join(prefix, name)
        value = data.get(name)
        if name in limits and isinstance(value, list) and len(value) > limits[name]:
            raise ConfigError(
                source, dotted, f"{len(value)} entries, more than the {limits[name]} allowed"
            )
        if name not in data:
            no_default = f.default is dataclasses.MISSING
            if no_default and f.default_factory is dataclasses.MISSING:
                raise ConfigError(source, dotted, "missing value (this key is required)")
            continue
        kwargs[name] = _convert(hints[name], data[name], source, dotted)
    try:
        return cls(**kwargs)
    except ParameterError as exc:
        raise ConfigError(source, _join(prefix, exc.field), exc.message) from None


def _convert(tp: Any, value: Any, source: str, dotted: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        return build(tp, value, source, dotted)  # type: ignore[arg-type]
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _convert(inner[0], value, source, dotted)
        raise TypeError(f"unsupported union type for {dotted}: {tp}")
    if origin is typing.Literal:
        if value not in args:
            choices = ", ".join(repr(a) for a in args)
            raise ConfigError(source, dotted, f"must be one of {choices}, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, list):
            raise ConfigError(source, dotted, f"must be an array, got {_tname(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            item_types = [args[0]] * len(value)
            if dataclasses.is_dataclass(args[0]) and not value:
                raise ConfigError(source, dotted, "must have at least one entry")
        else:
            if len(value) != len(args):
                raise ConfigError(
                    source, dotted, f"must have {len(args)} elements, got {len(value)}"
                )
            item_types = list(args)
        return tuple(
            _convert(t, v, source, f"{dotted}[{i}]")
            for i, (t, v) in enumerate(zip(item_types, value, strict=True))
        )
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(source, dotted, f"must be a number, got {_tname(value)}")
        if not math.isfinite(value):
            raise ConfigError(source, dotted, f"must be finite, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(source, dotted, f"must be an integer, got {_tname(value)}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(source, dotted, f"must be true or false, got {_tname(value)}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(source, dotted, f"must be a string, got {_tname(value)}")
        return value
    raise TypeError(f"unsupported field type for {dotted}: {tp}")


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def _tname(value: Any) -> str:
    return {
        dict: "a table",
        list: "an array",
        str: "a string",
        bool: "a boolean",
        int: "an integer",
        float: "a number",
    }.get(type(value), type(value).__name__) + f" ({value!r})"
