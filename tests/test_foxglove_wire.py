"""Tests of pursuit_replay.foxglove_wire: its bytes equal foxglove-sdk's own encoder's.

foxglove-sdk's message classes (``foxglove.messages``) and their ``encode()`` (the SDK's Rust
prost encoder) are the independent implementation: every message built here both ways must
encode to the same bytes, for ordinary values, zeros and negative zeros (left out), NaN
(kept), empty sub-messages (kept), long lists and strings (multi-byte lengths) and times
before and after the epoch.
"""

from __future__ import annotations

import math

import foxglove.messages as fm
import numpy as np
import pytest

from pursuit_replay import foxglove_wire as W

RNG = np.random.default_rng(7)


def sdk_color(c):
    return fm.Color(r=c[0], g=c[1], b=c[2], a=c[3])


def sdk_pose(p, q=(0.0, 0.0, 0.0, 1.0)):
    return fm.Pose(position=fm.Vector3(x=p[0], y=p[1], z=p[2]),
                   orientation=fm.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))


def wire_pose(p, q=(0.0, 0.0, 0.0, 1.0)):
    return W.pose(W.vector3(*p), W.quaternion(*q))


def points_bytes(xyz):
    flat, _, _ = W.encode_points(W.POINTS_KEY, xyz)
    return flat


VALUES = [0.0, -0.0, 1.0, -2.5, 1e-300, 123456.789, math.nan, 5e-324]


def test_varint_matches_protobufs_examples():
    # protobuf.dev encoding guide: 1 → 01, 150 → 96 01; int64 −1 → ten bytes
    assert W.varint(1) == b"\x01" and W.varint(150) == b"\x96\x01"
    assert W.varint(-1) == b"\xff" * 9 + b"\x01"
    assert W.varint(0) == b"\x00" and W.varint(2**63 - 1) == b"\xff" * 8 + b"\x7f"


@pytest.mark.parametrize("v", VALUES)
def test_scalars_and_small_messages(v):
    assert W.color(v, 0.5, v, 1.0) == fm.Color(r=v, g=0.5, b=v, a=1.0).encode()
    assert W.pose(W.vector3(v, v, 0.0), W.quaternion(0.0, v, 0.0, 1.0)) == \
        sdk_pose((v, v, 0.0), (0.0, v, 0.0, 1.0)).encode()
    assert W.pose(None, None) == fm.Pose().encode() == b""
    assert W.pose(b"", None) == fm.Pose(position=fm.Vector3(x=0.0, y=0.0, z=0.0)).encode()


@pytest.mark.parametrize("ns", [0, 1, 999_999_999, 1_000_000_000, 1_401_580_800_123_456_789,
                                (2**32 - 1) * 10**9])
def test_timestamps(ns):
    sec, nanos = divmod(ns, 1_000_000_000)
    want = fm.SceneEntity(timestamp=fm.Timestamp(sec, nanos)).encode()
    assert W.entity(W.timestamp(ns), "", "") == want


@pytest.mark.parametrize("ns", [-1, 2**32 * 10**9])
def test_timestamps_the_sdk_cannot_hold_are_refused(ns):
    sec, nanos = divmod(ns, 1_000_000_000)
    with pytest.raises(OverflowError):
        fm.Timestamp(sec, nanos)
    with pytest.raises(ValueError, match="1970-2106"):
        W.timestamp(ns)


def test_points_in_bulk_equal_point3_messages():
    xyz = RNG.standard_normal((500, 3))
    xyz[::7, 2] = 0.0
    xyz[::11, 0] = -0.0
    xyz[::13] = 0.0
    xyz[5, 1] = np.nan  # a non-finite point is left out, as the exporter leaves it out
    xyz[9, 2] = np.inf
    flat, offsets, kept = W.encode_points(W.POINTS_KEY, xyz)
    ok = np.isfinite(xyz).all(axis=1)
    np.testing.assert_array_equal(kept, np.flatnonzero(ok))
    want = fm.LinePrimitive(points=[fm.Point3(x=p[0], y=p[1], z=p[2]) for p in xyz[ok].tolist()]).encode()
    assert flat == want
    assert offsets[-1] == len(flat) and offsets.size == kept.size + 1
    # each slice is one point
    for k in (0, 1, 12, kept.size - 1):
        p = xyz[kept[k]]
        assert flat[offsets[k]:offsets[k + 1]] == \
            fm.LinePrimitive(points=[fm.Point3(x=p[0], y=p[1], z=p[2])]).encode()
    empty, off0, kept0 = W.encode_points(W.POINTS_KEY, np.empty((0, 3)))
    assert empty == b"" and off0.tolist() == [0] and kept0.size == 0
    with pytest.raises(ValueError):
        W.encode_points(200, xyz)


@pytest.mark.parametrize("name, code", [("LineStrip", W.LINE_STRIP), ("LineLoop", W.LINE_LOOP),
                                        ("LineList", W.LINE_LIST)])
def test_lines(name, code):
    kind = getattr(fm.LinePrimitiveLineType, name)
    xyz = RNG.uniform(-1e3, 1e3, (300, 3))  # > 127 points: multi-byte lengths
    c = (0.1, 0.0, 0.9, 0.85)
    for thickness, inv, n in ((0.004, False, 300), (0.0, True, 3), (2.0, False, 0)):
        sdk = fm.LinePrimitive(type=kind, thickness=thickness, scale_invariant=inv, color=sdk_color(c),
                               points=[fm.Point3(x=p[0], y=p[1], z=p[2]) for p in xyz[:n].tolist()])
        ours = W.line(points_bytes(xyz[:n]), kind=code, thickness=thickness, scale_invariant=inv,
                      color_body=W.color(*c))
        assert ours == sdk.encode()
    assert W.line(b"") == fm.LinePrimitive().encode() == b""


def test_spheres_texts_entities_and_updates():
    ts_ns = 1_401_580_800_000_000_000 + 3 * 3600 * 10**9
    sec, nanos = divmod(ts_ns, 10**9)
    centres = RNG.standard_normal((6, 3)) * 100
    centres[2] = (0.0, 5.0, 0.08)
    size, col = (1.5, 1.5, 1.5), (0.0, 0.45, 0.7, 1.0)
    sdk_spheres = [fm.SpherePrimitive(pose=sdk_pose(p), size=fm.Vector3(x=1.5, y=1.5, z=1.5), color=sdk_color(col))
                   for p in centres.tolist()]
    our_spheres = [W.sphere(wire_pose(p), W.vector3(*size), W.color(*col)) for p in centres.tolist()]
    long_label = "site " * 40  # > 127 bytes
    sdk_texts = [fm.TextPrimitive(pose=sdk_pose(p), billboard=True, font_size=14.0, scale_invariant=True,
                                  color=sdk_color((0.0, 0.0, 0.0, 1.0)), text=t)
                 for p, t in zip(centres.tolist(), ["0", "12", "", long_label, "ü", "5"])]
    our_texts = [W.text(wire_pose(p), t, billboard=True, font_size=14.0, scale_invariant=True,
                        color_body=W.color(0.0, 0.0, 0.0, 1.0))
                 for p, t in zip(centres.tolist(), ["0", "12", "", long_label, "ü", "5"])]
    assert our_texts[0] == sdk_texts[0].encode()
    assert W.text(b"", "x") == fm.TextPrimitive(pose=fm.Pose(), text="x").encode()
    pts = RNG.standard_normal((40, 3))
    sdk_line = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, thickness=0.01,
                                color=sdk_color((0.1, 0.2, 0.3, 0.8)),
                                points=[fm.Point3(x=p[0], y=p[1], z=p[2]) for p in pts.tolist()])
    our_line = W.line(points_bytes(pts), thickness=0.01, color_body=W.color(0.1, 0.2, 0.3, 0.8))
    sdk_entities = [
        fm.SceneEntity(timestamp=fm.Timestamp(sec, nanos), frame_id="world", id="vehicles",
                       spheres=sdk_spheres, texts=sdk_texts),
        fm.SceneEntity(timestamp=fm.Timestamp(sec, nanos), frame_id="world", id="reference",
                       spheres=sdk_spheres[:2], lines=[sdk_line, sdk_line]),
        fm.SceneEntity(timestamp=fm.Timestamp(sec, nanos), frame_id="world", id="front", lines=[]),
        fm.SceneEntity(timestamp=fm.Timestamp(0, 0), frame_id="w" * 200, id="e" * 130),
    ]
    ts = W.timestamp(ts_ns)
    our_entities = [
        W.entity(ts, "world", "vehicles", spheres=our_spheres, texts=our_texts),
        W.entity(ts, "world", "reference", spheres=our_spheres[:2], lines=[our_line, our_line]),
        W.entity(ts, "world", "front", lines=[]),
        W.entity(W.timestamp(0), "w" * 200, "e" * 130),
    ]
    for ours, sdk in zip(our_entities, sdk_entities):
        assert ours == sdk.encode()
    assert W.scene_update(our_entities) == fm.SceneUpdate(entities=sdk_entities).encode()
    assert W.scene_update([]) == fm.SceneUpdate(entities=[]).encode()


def test_bulk_spheres_and_texts_equal_the_sdks_entities():
    """sphere_fields / text_fields of many points at once: each step's slice, as an entity, is
    the SDK's entity of the same spheres and texts (colours by an index, labels by site)."""
    n, T = 5, 9
    xy = RNG.standard_normal((T, n, 2)) * 50
    xy[2, 1] = np.nan  # left out
    xy[3, 0, 0] = 0.0
    xyz = np.concatenate([xy, np.full((T, n, 1), 0.08)], -1).reshape(-1, 3)
    palette = [(0.0, 0.45, 0.7, 1.0), (0.9, 0.6, 0.0, 1.0), (0.8, 0.0, 0.0, 1.0), (0.5, 0.0, 0.5, 1.0)]
    fate = RNG.integers(0, 4, T * n)
    flat, off, kept = W.encode_points(W.POSITION_KEY, xyz)
    sph = W.sphere_fields(flat, off, W.vector3(2.0, 2.0, 2.0),
                          [W.color(*c) for c in palette], fate[kept])
    labels = [str(j) for j in range(n - 1)] + [""]
    txt = W.text_fields(flat, off, labels, kept % n, billboard=True, font_size=14.0,
                        scale_invariant=True, color_body=W.color(0.0, 0.0, 0.0, 1.0))
    cut = np.searchsorted(kept, np.arange(T + 1) * n)
    for t in range(T):
        rows = [i for i in range(t * n, (t + 1) * n) if np.isfinite(xyz[i]).all()]
        want = fm.SceneEntity(
            timestamp=fm.Timestamp(t, 0), frame_id="world", id="vehicles",
            spheres=[fm.SpherePrimitive(pose=sdk_pose(xyz[i]), size=fm.Vector3(x=2.0, y=2.0, z=2.0),
                                        color=sdk_color(palette[fate[i]])) for i in rows],
            texts=[fm.TextPrimitive(pose=sdk_pose(xyz[i]), billboard=True, font_size=14.0,
                                    scale_invariant=True, color=sdk_color((0.0, 0.0, 0.0, 1.0)),
                                    text=labels[i % n]) for i in rows]).encode()
        got = W.entity(W.timestamp(t * 10**9), "world", "vehicles",
                       sphere_fields=b"".join(sph[cut[t]:cut[t + 1]]), text_fields=b"".join(txt[cut[t]:cut[t + 1]]))
        assert got == want
