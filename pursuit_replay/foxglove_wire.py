"""The protobuf wire format of ``foxglove.SceneUpdate``, written in bulk with numpy.

The Foxglove export (:mod:`pursuit_replay.foxglove_export`) draws the paper's map (Figs. 2, 6
and 11: the true front, C2 lines, FPs and vehicle trails) as one ``foxglove.SceneUpdate`` per
step. Built with foxglove-sdk's message classes, every point of a contour or a trail is one
Python ``Point3`` object, most of the export's time. This module writes the same bytes from
arrays: a whole mission's points are encoded in one numpy pass and each line is a slice of it.

The bytes are those of the official encoder (foxglove-sdk's, prost): proto3 fields in field
number order, a scalar equal to zero left out (``-0.0`` too; NaN is kept), a sub-message
present whenever it is given, even empty. The message definitions are Foxglove's own
(``foxglove.SceneUpdate.get_schema()``, a ``FileDescriptorSet``), and ``tests/test_foxglove_wire.py``
compares these bytes with foxglove-sdk's ``encode()`` of the same messages. Only the fields the
exporter uses are written: ``SceneUpdate.entities``; ``SceneEntity`` ``timestamp``,
``frame_id``, ``id``, ``spheres``, ``lines``, ``texts``; the primitives' pose, size, colour,
thickness, type, points, text and flags.

References
----------
Protocol Buffers, "Encoding" (protobuf.dev/programming-guides/encoding): varints, wire types 1
(64-bit) and 2 (length-delimited), field order and default values in proto3.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Sequence

import numpy as np

__all__ = ["varint", "color", "vector3", "quaternion", "pose", "timestamp", "encode_points",
           "line", "sphere", "text", "entity", "scene_update", "sphere_fields", "text_fields",
           "POINTS_KEY", "POSITION_KEY",
           "LINE_STRIP", "LINE_LOOP", "LINE_LIST"]

#: foxglove.LinePrimitive.Type
LINE_STRIP, LINE_LOOP, LINE_LIST = 0, 1, 2
#: the key byte of LinePrimitive.points (field 5) and of Pose.position (field 1), wire type 2
POINTS_KEY, POSITION_KEY = (5 << 3) | 2, (1 << 3) | 2

_D = struct.Struct("<d")


def varint(n: int) -> bytes:
    """Base-128 varint of ``n`` (a negative int64 as its 64-bit two's complement)."""
    if n < 0:
        n &= (1 << 64) - 1
    out = bytearray()
    while n >= 0x80:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


_SMALL = tuple(varint(i) for i in range(1 << 14))  # every one- and two-byte varint
_LEN_KEY = tuple(varint((num << 3) | 2) for num in range(16))


def _len(num: int, body: bytes) -> bytes:
    """A length-delimited field: key, length, body."""
    n = len(body)
    return _LEN_KEY[num] + (_SMALL[n] if n < 16384 else varint(n)) + body


def _double(num: int, v: float) -> bytes:
    return b"" if v == 0.0 else bytes(((num << 3) | 1,)) + _D.pack(v)


def _doubles(*values: float) -> bytes:
    return b"".join(_double(i, float(v)) for i, v in enumerate(values, 1))


def color(r: float, g: float, b: float, a: float) -> bytes:
    """``foxglove.Color`` (channels 0–1)."""
    return _doubles(r, g, b, a)


def vector3(x: float, y: float, z: float) -> bytes:
    """``foxglove.Vector3`` (or ``Point3``: the same fields)."""
    return _doubles(x, y, z)


def quaternion(x: float, y: float, z: float, w: float) -> bytes:
    """``foxglove.Quaternion``."""
    return _doubles(x, y, z, w)


def pose(position: bytes | None, orientation: bytes | None) -> bytes:
    """``foxglove.Pose`` of a ``vector3`` body and a ``quaternion`` body (None: absent)."""
    return ((b"" if position is None else _len(1, position))
            + (b"" if orientation is None else _len(2, orientation)))


def timestamp(ns: int) -> bytes:
    """``google.protobuf.Timestamp`` of ``ns`` nanoseconds since the epoch (seconds, nanos ≥ 0).

    Raises ValueError outside 1970 – 2106 (foxglove-sdk's ``Timestamp`` holds unsigned 32-bit
    seconds)."""
    sec, nanos = divmod(int(ns), 1_000_000_000)
    if not 0 <= sec < 2**32:
        raise ValueError(f"time {ns} ns is outside 1970-2106, which a Foxglove timestamp holds")
    return ((b"" if sec == 0 else b"\x08" + varint(sec))
            + (b"" if nanos == 0 else b"\x10" + varint(nanos)))


def encode_points(key: int, xyz: np.ndarray) -> tuple[bytes, np.ndarray, np.ndarray]:
    """Encode points as repeated ``Point3``/``Vector3`` fields with key byte ``key``, in one pass.

    Parameters
    ----------
    key : int
        The field's key byte (< 128): :data:`POINTS_KEY` for ``LinePrimitive.points``,
        :data:`POSITION_KEY` for ``Pose.position``.
    xyz : (M, 3) array
        Points; a point with a non-finite coordinate is left out.

    Returns
    -------
    flat : bytes
        The fields of the kept points, one after another.
    offsets : (K + 1,) int64 array
        Point k's field is ``flat[offsets[k]:offsets[k + 1]]``.
    kept : (K,) int64 array
        The row of ``xyz`` of each kept point.
    """
    if not 0 < key < 0x80:
        raise ValueError(f"key {key} does not fit one byte")
    xyz = np.asarray(xyz, dtype="<f8").reshape(-1, 3)
    kept = np.flatnonzero(np.isfinite(xyz).all(axis=1))
    pts = xyz[kept]
    n = pts.shape[0]
    rec = np.empty((n, 29), np.uint8)  # key, length, then (tag, 8 bytes) for x, y, z
    nonzero = pts != 0.0
    rec[:, 0] = key
    rec[:, 1] = 9 * nonzero.sum(axis=1)
    keep = np.ones((n, 29), bool)
    raw = np.ascontiguousarray(pts).view(np.uint8).reshape(n, 3, 8)
    for i in range(3):
        at = 2 + 9 * i
        rec[:, at] = ((i + 1) << 3) | 1
        rec[:, at + 1:at + 9] = raw[:, i]
        keep[:, at:at + 9] = nonzero[:, i:i + 1]
    offsets = np.zeros(n + 1, np.int64)
    np.cumsum(2 + rec[:, 1].astype(np.int64), out=offsets[1:])
    return rec[keep].tobytes(), offsets, kept


def line(points: bytes, *, kind: int = LINE_STRIP, thickness: float = 0.0,
         color_body: bytes | None = None, scale_invariant: bool = False) -> bytes:
    """``foxglove.LinePrimitive`` of already encoded ``points`` fields (:func:`encode_points`
    with :data:`POINTS_KEY`)."""
    return ((b"\x08" + varint(kind) if kind else b"") + _double(3, thickness)
            + (b"\x20\x01" if scale_invariant else b"") + points
            + (b"" if color_body is None else _len(6, color_body)))


def sphere(pose_body: bytes, size_body: bytes, color_body: bytes) -> bytes:
    """``foxglove.SpherePrimitive``."""
    return _len(1, pose_body) + _len(2, size_body) + _len(3, color_body)


def text(pose_body: bytes, label: str, *, billboard: bool = False, font_size: float = 0.0,
         scale_invariant: bool = False, color_body: bytes | None = None) -> bytes:
    """``foxglove.TextPrimitive``."""
    raw = label.encode()
    return (_len(1, pose_body) + (b"\x10\x01" if billboard else b"") + _double(3, font_size)
            + (b"\x20\x01" if scale_invariant else b"")
            + (b"" if color_body is None else _len(5, color_body))
            + (_len(6, raw) if raw else b""))


def entity(timestamp_body: bytes, frame_id: str, eid: str, *, spheres: Iterable[bytes] = (),
           lines: Iterable[bytes] = (), texts: Iterable[bytes] = (), sphere_fields: bytes = b"",
           text_fields: bytes = b"") -> bytes:
    """``foxglove.SceneEntity`` of primitive bodies (:func:`sphere`, :func:`line`, :func:`text`),
    or of spheres and texts already encoded as the entity's fields (``sphere_fields``,
    ``text_fields``: slices of :func:`sphere_fields` / :func:`text_fields`), written after
    the ``spheres`` / ``texts`` bodies."""
    frame, name = frame_id.encode(), eid.encode()
    return b"".join((_len(1, timestamp_body), _len(2, frame) if frame else b"",
                     _len(3, name) if name else b"", *(_len(9, s) for s in spheres), sphere_fields,
                     *(_len(11, ln) for ln in lines), *(_len(13, t) for t in texts), text_fields))


def scene_update(entities: Sequence[bytes]) -> bytes:
    """``foxglove.SceneUpdate`` of :func:`entity` bodies (no deletions)."""
    return b"".join(_len(2, e) for e in entities)


# ---- many messages of one kind at once ----------------------------------------------------------
def _fields_of(flat: bytes, offsets: np.ndarray) -> list[bytes]:
    off = np.asarray(offsets).tolist()
    return [flat[a:b] for a, b in zip(off[:-1], off[1:])]


def sphere_fields(flat: bytes, offsets: np.ndarray, size_body: bytes, colors: Sequence[bytes],
                  color_index: np.ndarray) -> list[bytes]:
    """``SceneEntity.spheres`` fields, one per point: a sphere at each ``Pose.position`` field of
    ``flat`` / ``offsets`` (:func:`encode_points` with :data:`POSITION_KEY`), no rotation, of
    size ``size_body`` and colour ``colors[color_index[i]]``; the bytes of :func:`sphere` as
    entity fields."""
    tails = [_len(2, size_body) + _len(3, c) for c in colors]
    return _posed_fields(9, flat, offsets, tails, color_index)


def text_fields(flat: bytes, offsets: np.ndarray, labels: Sequence[str], label_index: np.ndarray, *,
                billboard: bool = False, font_size: float = 0.0, scale_invariant: bool = False,
                color_body: bytes | None = None) -> list[bytes]:
    """``SceneEntity.texts`` fields, one per point: :func:`text` at each position field, no
    rotation, reading ``labels[label_index[i]]``."""
    middle = ((b"\x10\x01" if billboard else b"") + _double(3, font_size)
              + (b"\x20\x01" if scale_invariant else b"")
              + (b"" if color_body is None else _len(5, color_body)))
    tails = [middle + (_len(6, s.encode()) if s else b"") for s in labels]
    return _posed_fields(13, flat, offsets, tails, label_index)


def _posed_fields(field: int, flat: bytes, offsets: np.ndarray, tails: Sequence[bytes],
                  tail_index: np.ndarray) -> list[bytes]:
    """Length-delimited ``field`` entries, one per point: a ``pose`` (field 1: the position
    field, no rotation) followed by ``tails[tail_index[i]]``."""
    orient = pose(None, quaternion(0.0, 0.0, 0.0, 1.0))
    small, key = _SMALL, _LEN_KEY
    out = []
    for pos, k in zip(_fields_of(flat, offsets), np.asarray(tail_index).tolist()):
        p = pos + orient
        body = key[1] + small[len(p)] + p + tails[k]
        out.append(key[field] + (small[len(body)] if len(body) < 16384 else varint(len(body))) + body)
    return out
