"""Columnar decoding of many protobuf messages that share one wire layout.

A log holds thousands of messages of one type written by one writer; most have byte-identical
structure (the same field keys, lengths and strings) and differ only in their numbers. This module
decodes such a batch at numpy speed instead of one message at a time in Python:

1. group the messages by byte length;
2. walk the first message of a group once, recording where every numeric leaf lies
   (:func:`layout`);
3. check, vectorised over the group, that every other byte (keys, lengths, strings) equals the
   first message's — the *template*;
4. read every leaf of every message at once from the (n, length) byte matrix: fixed64 doubles and
   packed doubles with ``view('<f8')``, varints by summing their 7-bit groups.

Messages that do not fit their group's template (a zero field omitted, a different frame id) are
decoded one at a time by the same walker, so the result never depends on the fast path.

A leaf is named by its path of field numbers with repeated-message indices, e.g. ``(1, 0, 4, 1)``
is ``transforms[0].translation.x`` of a foxglove.FrameTransforms.
"""

from __future__ import annotations

import struct
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

Path_ = tuple[int, ...]

_F64 = struct.Struct("<d")


@dataclass(frozen=True)
class Leaf:
    path: Path_
    kind: str        # "varint", "f64", "f32", "packed_f64", "packed_f32", "packed_i32", "bytes"
    offset: int      # first byte of the value
    length: int      # bytes of the value


def varint(b: bytes | memoryview, off: int) -> tuple[int, int]:
    """The protobuf varint at ``off`` and the offset after it, the one-byte case first (bytes index
    faster than a memoryview; both work)."""
    x = b[off]
    if x < 0x80:
        return x, off + 1
    result, shift, off = x & 0x7F, 7, off + 1
    while True:
        x = b[off]
        off += 1
        result |= (x & 0x7F) << shift
        if x < 0x80:
            return result, off
        shift += 7


def layout(b: bytes, schema: dict[int, object], base: Path_ = (), off: int = 0, end: int | None = None
           ) -> list[Leaf]:
    """The numeric leaves of one message.

    ``schema`` maps a field number to its kind: ``"varint"``, ``"f64"`` (double / fixed64),
    ``"f32"``, ``"packed_f64"``, ``"packed_f32"``, ``"packed_i32"`` (sfixed32), ``"bytes"``
    (strings: part of the template), or a nested schema dict for a message field. Repeated
    message fields get an index in the path in order of appearance; fields not in the schema are
    skipped (and, as template bytes, must match across the group).
    """
    end = len(b) if end is None else end
    leaves: list[Leaf] = []
    seen: dict[int, int] = defaultdict(int)
    while off < end:
        key, off = varint(b, off)
        num, wt = key >> 3, key & 7
        kind = schema.get(num)
        if wt == 0:
            start = off
            _, off = varint(b, off)
            if kind == "varint":
                leaves.append(Leaf(base + (num,), "varint", start, off - start))
        elif wt == 1:
            if kind == "f64":
                leaves.append(Leaf(base + (num,), "f64", off, 8))
            off += 8
        elif wt == 5:
            if kind == "f32":
                leaves.append(Leaf(base + (num,), "f32", off, 4))
            off += 4
        elif wt == 2:
            ln, off = varint(b, off)
            if isinstance(kind, dict):
                i = seen[num]
                seen[num] += 1
                leaves += layout(b, kind, base + (num, i), off, off + ln)
            elif kind in ("packed_f64", "packed_f32", "packed_i32"):
                leaves.append(Leaf(base + (num,), str(kind), off, ln))
            elif kind == "bytes":
                leaves.append(Leaf(base + (num,), "bytes", off, ln))
            off += ln
        else:
            raise ValueError(f"unsupported protobuf wire type {wt}")
    if off != end:
        raise ValueError("a protobuf field runs past the end of its message")
    return leaves


def _values(mat: np.ndarray, leaf: Leaf) -> np.ndarray:
    """Leaf values for every row of an (n, L) uint8 matrix of same-layout messages."""
    seg = mat[:, leaf.offset:leaf.offset + leaf.length]
    if leaf.kind == "varint":
        shifts = (7 * np.arange(leaf.length, dtype=np.uint64))
        return ((seg.astype(np.uint64) & np.uint64(0x7F)) << shifts).sum(axis=1).astype(np.int64)
    if leaf.kind in ("f64", "packed_f64"):
        out = np.ascontiguousarray(seg).view("<f8")
        return out[:, 0] if leaf.kind == "f64" else out
    if leaf.kind in ("f32", "packed_f32"):
        out = np.ascontiguousarray(seg).view("<f4")
        return out[:, 0] if leaf.kind == "f32" else out
    if leaf.kind == "packed_i32":
        return np.ascontiguousarray(seg).view("<i4")
    raise ValueError(leaf.kind)


_SCALAR = {"f64": struct.Struct("<d"), "f32": struct.Struct("<f")}
_PACKED = {"packed_f64": "<f8", "packed_f32": "<f4", "packed_i32": "<i4"}


def _one(b: bytes, leaves: list[Leaf]) -> dict[Path_, object]:
    """Leaf values of a single message (the slow path for messages off their group's template)."""
    out: dict[Path_, object] = {}
    for lf in leaves:
        if lf.kind == "varint":
            out[lf.path] = varint(b, lf.offset)[0]
        elif lf.kind in _SCALAR:
            out[lf.path] = _SCALAR[lf.kind].unpack_from(b, lf.offset)[0]
        elif lf.kind == "bytes":
            out[lf.path] = b[lf.offset:lf.offset + lf.length].decode("utf-8", "replace")
        else:
            out[lf.path] = np.frombuffer(b, dtype=_PACKED[lf.kind], count=lf.length // int(_PACKED[lf.kind][-1]),
                                         offset=lf.offset)
    return out


def decode(messages: Sequence[bytes], schema: dict[int, object]) -> list[dict[Path_, object]]:
    """Leaf values of every message: ``result[i][path]`` (a scalar, or an array for packed fields).

    Equivalent to walking each message with :func:`layout`; fast when the batch shares layouts.
    A path absent from a message (proto3 omits zeros) is absent from its dict.
    """
    out: list[dict[Path_, object] | None] = [None] * len(messages)
    groups: dict[int, list[int]] = defaultdict(list)
    for i, m in enumerate(messages):
        groups[len(m)].append(i)
    for length, idx in groups.items():
        first = messages[idx[0]]
        leaves = layout(first, schema)
        if len(idx) == 1 or length == 0:
            out[idx[0]] = _one(first, leaves)
            for j in idx[1:]:
                out[j] = _one(messages[j], layout(messages[j], schema))
            continue
        mat = np.frombuffer(b"".join(messages[j] for j in idx), dtype=np.uint8).reshape(len(idx), length)
        fits = _fits(mat, leaves, length)
        good = np.flatnonzero(fits)
        strs = {lf.path: first[lf.offset:lf.offset + lf.length].decode("utf-8", "replace")
                for lf in leaves if lf.kind == "bytes"}
        cols = {lf.path: _values(mat[good], lf) for lf in leaves if lf.kind != "bytes"}
        cols.update({p: np.full(len(good), v, dtype=object) for p, v in strs.items()})
        for k, j in enumerate(good):
            out[idx[j]] = {p: v[k] for p, v in cols.items()}
        for j in np.flatnonzero(~fits):
            m = messages[idx[j]]
            out[idx[j]] = _one(m, layout(m, schema))
    return out  # type: ignore[return-value]


def decode_columns(messages: Sequence[bytes], schema: dict[int, object], paths: dict[str, Path_],
                   defaults: dict[str, float] | None = None, arrays: dict[str, Path_] | None = None,
                   strings: dict[str, Path_] | None = None, count: int | None = None) -> dict[str, Any]:
    """Named scalar leaves as float64 arrays over the batch (absent leaves take ``defaults`` or 0),
    named packed leaves (``arrays``) as a list with one numpy array per message, named string
    leaves (``strings``) as an object array ("" when absent), and with ``count = N`` a column
    ``"#N"`` holding how many items of the repeated top-level message field N each message has.

    Faster than :func:`decode` when only scalars are wanted: no per-message dicts. Messages off
    their group's template form the next template, so a batch with a few layouts per length
    (a varint's bytes shifting between two fields) costs a few walks, not one per message.
    """
    defaults = defaults or {}
    arrays = arrays or {}
    n = len(messages)
    cols: dict[str, Any] = {name: np.full(n, defaults.get(name, 0.0), dtype=np.float64) for name in paths}
    for name, _path in arrays.items():
        cols[name] = [np.zeros(0)] * n
    strings = strings or {}
    for name in strings:
        cols[name] = np.full(n, "", dtype=object)
    if count is not None:
        cols[f"#{count}"] = np.zeros(n, dtype=np.int64)
    groups: dict[int, list[int]] = defaultdict(list)
    for i, m in enumerate(messages):
        groups[len(m)].append(i)
    for length, idx_list in groups.items():
        idx = np.asarray(idx_list)
        if length == 0:
            continue
        mat = np.frombuffer(b"".join(messages[j] for j in idx_list), dtype=np.uint8).reshape(len(idx), length)
        todo = np.arange(len(idx))
        while len(todo):
            leaves = layout(messages[idx[todo[0]]], schema)
            sub = mat[todo]
            fits = _fits(sub, leaves, length)
            good = todo[fits]
            by_path = {lf.path: lf for lf in leaves}
            for name, path in paths.items():
                lf = by_path.get(path)
                if lf is not None:
                    cols[name][idx[good]] = _values(mat[good], lf)
            tmpl = messages[idx[todo[0]]]
            for name, path in strings.items():
                lf = by_path.get(path)
                if lf is not None:
                    cols[name][idx[good]] = tmpl[lf.offset:lf.offset + lf.length].decode("utf-8", "replace")
            if count is not None:
                items = {lf.path[1] for lf in leaves if len(lf.path) > 1 and lf.path[0] == count}
                cols[f"#{count}"][idx[good]] = len(items)
            for name, path in arrays.items():
                lf = by_path.get(path)
                if lf is not None:
                    block = _values(mat[good], lf)
                    lst = cols[name]
                    for k, j in enumerate(idx[good]):
                        lst[j] = block[k]
            todo = todo[~fits]
    return cols


def _fits(mat: np.ndarray, leaves: list[Leaf], length: int) -> np.ndarray:
    """Which rows share row 0's template: equal bytes outside the leaves, varints of equal size."""
    struct_mask = np.ones(length, dtype=bool)
    for lf in leaves:
        if lf.kind != "bytes":  # strings are part of the template
            struct_mask[lf.offset:lf.offset + lf.length] = False
    fits = np.all(mat[:, struct_mask] == mat[0, struct_mask], axis=1)
    for lf in leaves:
        if lf.kind == "varint":
            cont = mat[:, lf.offset:lf.offset + lf.length] & 0x80
            want = np.r_[np.full(lf.length - 1, 0x80, np.uint8), np.uint8(0)]
            fits &= np.all(cont == want, axis=1)
    return fits


# Schemas of the foxglove messages opal reads (field numbers from foxglove's .proto files).
TIMESTAMP = {1: "varint", 2: "varint"}
VECTOR3 = {1: "f64", 2: "f64", 3: "f64"}
QUATERNION = {1: "f64", 2: "f64", 3: "f64", 4: "f64"}
POSE = {1: VECTOR3, 2: QUATERNION}
LASER_SCAN = {1: TIMESTAMP, 2: "bytes", 3: POSE, 4: "f64", 5: "f64", 6: "packed_f64", 7: "packed_f64"}
FRAME_TRANSFORM = {1: TIMESTAMP, 2: "bytes", 3: "bytes", 4: VECTOR3, 5: QUATERNION}
FRAME_TRANSFORMS = {1: FRAME_TRANSFORM}
POSE_IN_FRAME = {1: TIMESTAMP, 2: "bytes", 3: POSE}
