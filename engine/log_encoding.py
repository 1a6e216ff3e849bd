"""A block of rows as MCAP Message records with JSON data, in compiled code.

Each message is the JSON object ``orjson.dumps({field: value, ...})`` would
write for that cycle's fields (the tests compare them byte for byte), but a
block is encoded at once: every float of the block goes through one
``orjson.dumps`` of a numpy array (orjson's shortest round-trip formatting,
``null`` for NaN and infinities), and a compiled kernel splices those
numbers, the integers and booleans, and each channel's constant key text
into records laid end to end. No Python runs per message.

A channel's layout is a :class:`Template`: a list of operations (a literal
piece of text, or the next float / integer / boolean of the row) made once
from the field names, kinds and sizes of the channels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import orjson
from numba import njit
from numpy.typing import NDArray

from engine.mcap_writer import MESSAGE_HEADER_BYTES

OP_LITERAL, OP_FLOAT, OP_INT, OP_BOOL = 0, 1, 2, 3

Channels = dict[str, dict[str, np.ndarray]]
"""Per topic, per field, an array (n,) or (n, size): see engine.mcap_log.channels_of_rows."""


@dataclass(frozen=True)
class Template:
    """How the messages of a set of channels are spelled.

    Attributes
    ----------
    signature : tuple
        (topic, field, kind, size) of every field, in order: a block with
        another signature needs another template.
    op_kind, op_arg : ndarray of int64
        Operation o is a literal (arg: its index), or the row's float,
        integer or boolean column ``arg``.
    channel_ops : ndarray of int64, shape (n_channels + 1,)
        Channel c's operations are ``channel_ops[c] : channel_ops[c + 1]``.
    literal, literal_start, literal_len
        The literal texts laid end to end, and where each one is.
    """

    signature: tuple[tuple[str, str, str, int], ...]
    op_kind: NDArray[np.int64]
    op_arg: NDArray[np.int64]
    channel_ops: NDArray[np.int64]
    literal: NDArray[np.uint8]
    literal_start: NDArray[np.int64]
    literal_len: NDArray[np.int64]
    n_float: int
    n_int: int


def _kind(a: np.ndarray) -> str:
    if a.dtype == np.bool_:
        return "bool"
    if a.dtype.kind in "iu":
        return "int"
    if a.dtype.kind == "f":
        return "float"
    raise TypeError(f"a log field of dtype {a.dtype} (floats, integers or booleans only)")


def signature_of(channels: Channels) -> tuple[tuple[str, str, str, int], ...]:
    return tuple(
        (topic, name, _kind(a), a.shape[1] if a.ndim == 2 else 0)
        for topic, fields in channels.items()
        for name, a in fields.items()
    )


def make_template(channels: Channels) -> Template:
    """The template of these channels' messages (values are not read)."""
    sig = signature_of(channels)
    kinds: list[int] = []
    args: list[int] = []
    literals: list[bytes] = []
    text = b""  # literal text not yet emitted as an operation
    channel_ops = [0]
    n_float = n_int = 0

    def value(kind: str) -> None:
        nonlocal text, n_float, n_int
        literals.append(text)
        kinds.extend((OP_LITERAL, {"float": OP_FLOAT, "int": OP_INT, "bool": OP_BOOL}[kind]))
        args.append(len(literals) - 1)
        if kind == "float":
            args.append(n_float)
            n_float += 1
        else:
            args.append(n_int)
            n_int += 1
        text = b""

    for topic in channels:
        text = b"{"
        fields = [f for f in sig if f[0] == topic]
        for j, (_, name, kind, size) in enumerate(fields):
            text += (b"," if j else b"") + orjson.dumps(name) + b":"
            if size == 0:
                value(kind)
                continue
            text += b"["
            for i in range(size):
                if i:
                    text += b","
                value(kind)
            text += b"]"
        literals.append(text + b"}")
        kinds.append(OP_LITERAL)
        args.append(len(literals) - 1)
        channel_ops.append(len(kinds))
    lengths = np.array([len(x) for x in literals], np.int64)
    return Template(
        signature=sig,
        op_kind=np.array(kinds, np.int64),
        op_arg=np.array(args, np.int64),
        channel_ops=np.array(channel_ops, np.int64),
        literal=np.frombuffer(b"".join(literals), np.uint8).copy(),
        literal_start=np.concatenate(([0], np.cumsum(lengths)[:-1])).astype(np.int64),
        literal_len=lengths,
        n_float=n_float,
        n_int=n_int,
    )


def row_values(template: Template, channels: Channels, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The block's floats (n, n_float) and integers and booleans (n, n_int),
    in the template's order."""
    floats = np.empty((n, template.n_float))
    ints = np.empty((n, template.n_int), np.int64)
    fi = ii = 0
    for fields in channels.values():
        for a in fields.values():
            width = a.shape[1] if a.ndim == 2 else 1
            column = a.reshape(n, width)
            if a.dtype.kind == "f":
                floats[:, fi : fi + width] = column
                fi += width
            else:
                ints[:, ii : ii + width] = column
                ii += width
    return floats, ints


def encode_block(template: Template, channels: Channels, channel_ids: NDArray[np.int64],
                 last_sequence: NDArray[np.int64], log_ns: NDArray[np.int64],
                 ) -> tuple[NDArray[np.uint8], NDArray[np.int64]]:  # fmt: skip
    """Message records of n cycles, cycle by cycle, channel by channel.

    Parameters
    ----------
    channel_ids : (n_channels,) MCAP channel ids, in the channels' order.
    last_sequence : (n_channels,) each channel's sequence number so far;
        cycle k's message is numbered ``last_sequence + k + 1``.
    log_ns : (n,) log and publish time of each cycle, ns.

    Returns
    -------
    records : (total,) uint8, the records laid end to end.
    ends : (n * n_channels,) int64, where each record ends in ``records``.
    """
    n = len(log_ns)
    floats, ints = row_values(template, channels, n)
    text = np.frombuffer(orjson.dumps(floats.ravel(), option=orjson.OPT_SERIALIZE_NUMPY),
                         np.uint8)  # fmt: skip
    return _encode(text, template.n_float, ints, template.op_kind, template.op_arg,
                   template.channel_ops, template.literal, template.literal_start,
                   template.literal_len, np.asarray(channel_ids, np.int64),
                   np.asarray(last_sequence, np.int64), np.asarray(log_ns, np.int64))  # fmt: skip


def load_kernel() -> None:
    """Compile (or load from numba's cache) the encoder on a one-row block.

    The background log writer calls it before it forks, so that its child
    inherits the compiled kernel instead of compiling it (seconds; minutes
    on an emulated CPU) beside a run that may already have sockets open.
    """
    one = {"/c": {"x": np.zeros(1), "v": np.zeros((1, 2)), "i": np.zeros(1, np.int64),
                  "b": np.zeros(1, bool)}}  # fmt: skip
    ids = np.ones(1, np.int64)
    encode_block(make_template(one), one, ids, np.zeros(1, np.int64), np.zeros(1, np.int64))


@njit(cache=True)
def _token_spans(text, count):
    """Start and length of each number in orjson's ``[a,b,...]``."""
    start = np.empty(count, np.int64)
    length = np.empty(count, np.int64)
    pos = 1
    for j in range(count):
        s = pos
        while text[pos] != 44 and text[pos] != 93:  # ',' ']'
            pos += 1
        start[j] = s
        length[j] = pos - s
        pos += 1
    return start, length


@njit(cache=True)
def _int_len(v):
    n = 1
    if v < 0:
        n = 2
        v = -v
    while v >= 10:
        v //= 10
        n += 1
    return n


@njit(cache=True)
def _put_int(out, p, v, n):
    """Write v (n characters) at out[p:]."""
    if v < 0:
        out[p] = 45  # '-'
        v = -v
    q = p + n - 1
    while True:
        out[q] = 48 + v % 10
        v //= 10
        q -= 1
        if v == 0:
            break


@njit(cache=True)
def _put_le(out, p, v, n):
    for i in range(n):
        out[p + i] = (v >> (8 * i)) & 0xFF


@njit(cache=True)
def _copy(out, q, src, s, m):
    """out[q : q + m] = src[s : s + m]; returns q + m (a loop: these copies
    are a few bytes, where a slice assignment's set-up costs more)."""
    for i in range(m):
        out[q + i] = src[s + i]
    return q + m


_TRUE = np.frombuffer(b"true", np.uint8)
_FALSE = np.frombuffer(b"false", np.uint8)


@njit(cache=True)
def _encode(text, n_float, ints, op_kind, op_arg, channel_ops, literal, literal_start,
            literal_len, channel_ids, last_sequence, log_ns):  # fmt: skip
    n = log_ns.shape[0]
    n_ch = channel_ids.shape[0]
    fstart, flen = _token_spans(text, n * n_float)
    ends = np.empty(n * n_ch, np.int64)
    total = 0
    for k in range(n):
        for c in range(n_ch):
            size = MESSAGE_HEADER_BYTES
            for o in range(channel_ops[c], channel_ops[c + 1]):
                kind, a = op_kind[o], op_arg[o]
                if kind == OP_LITERAL:
                    size += literal_len[a]
                elif kind == OP_FLOAT:
                    size += flen[k * n_float + a]
                elif kind == OP_INT:
                    size += _int_len(ints[k, a])
                else:
                    size += 4 if ints[k, a] != 0 else 5
            total += size
            ends[k * n_ch + c] = total
    out = np.empty(total, np.uint8)
    p = 0
    for k in range(n):
        for c in range(n_ch):
            end = ends[k * n_ch + c]
            out[p] = 0x05  # Message
            _put_le(out, p + 1, end - p - 9, 8)
            _put_le(out, p + 9, channel_ids[c], 2)
            _put_le(out, p + 11, (last_sequence[c] + k + 1) & 0xFFFFFFFF, 4)
            _put_le(out, p + 15, log_ns[k], 8)
            _put_le(out, p + 23, log_ns[k], 8)
            q = p + MESSAGE_HEADER_BYTES
            for o in range(channel_ops[c], channel_ops[c + 1]):
                kind, a = op_kind[o], op_arg[o]
                if kind == OP_LITERAL:
                    q = _copy(out, q, literal, literal_start[a], literal_len[a])
                elif kind == OP_FLOAT:
                    q = _copy(out, q, text, fstart[k * n_float + a], flen[k * n_float + a])
                elif kind == OP_INT:
                    m = _int_len(ints[k, a])
                    _put_int(out, q, ints[k, a], m)
                    q += m
                elif ints[k, a] != 0:
                    q = _copy(out, q, _TRUE, 0, 4)
                else:
                    q = _copy(out, q, _FALSE, 0, 5)
            p = end
    return out, ends
