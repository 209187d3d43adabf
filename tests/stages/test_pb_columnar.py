"""Columnar protobuf decoding gives exactly what a message-by-message walk gives, whatever the mix
of layouts in the batch."""

from __future__ import annotations

import math

import numpy as np
from foxglove.messages import FrameTransform, FrameTransforms, LaserScan, Quaternion, Timestamp, Vector3
from google.protobuf import descriptor_pb2  # noqa: F401  (protobuf is installed with foxglove)

from stages import mcap_io
from stages import pb_columnar as pc

P = {"sec": (1, 0, 1, 0, 1), "ns": (1, 0, 1, 0, 2), "x": (1, 0, 4, 0, 1), "y": (1, 0, 4, 0, 2),
     "qz": (1, 0, 5, 0, 3), "qw": (1, 0, 5, 0, 4), "child1": (1, 1, 4, 0, 1)}


def _tf(rng: np.random.Generator, i: int) -> bytes:
    # zeros are omitted by proto3 and varints change size: many layouts in one batch
    x = 0.0 if i % 7 == 0 else float(rng.normal(0, 5))
    th = float(rng.uniform(-math.pi, math.pi))
    t = (int(rng.integers(0, 3)) * 10 ** int(rng.integers(0, 4)) * 1_000_000_000
         + int(rng.integers(0, 10 ** int(rng.integers(1, 9)))))
    ts = Timestamp(sec=t // 1_000_000_000, nsec=t % 1_000_000_000)
    return FrameTransforms(transforms=[
        FrameTransform(timestamp=ts, parent_frame_id="map", child_frame_id="base_link" if i % 11 else "odom",
                       translation=Vector3(x=x, y=float(rng.normal()), z=0.0),
                       rotation=Quaternion(x=0.0, y=0.0, z=math.sin(th / 2), w=math.cos(th / 2))),
        FrameTransform(timestamp=ts, parent_frame_id="base_link", child_frame_id="laser",
                       translation=Vector3(x=0.1 * (i % 3), y=0.0, z=0.4), rotation=Quaternion(w=1.0)),
    ]).encode()


def test_frame_transforms_match_the_walk():
    rng = np.random.default_rng(0)
    msgs = [_tf(rng, i) for i in range(2000)]
    cols = pc.decode_columns(msgs, pc.FRAME_TRANSFORMS, P)
    ref = [mcap_io.frame_transforms(m) for m in msgs]
    assert np.array_equal(cols["x"], [r[0][3] for r in ref])
    assert np.array_equal(cols["y"], [r[0][4] for r in ref])
    assert np.array_equal((cols["sec"] * 1e9 + cols["ns"]).astype(np.int64), [r[0][0] for r in ref])
    yaw = 2 * np.arctan2(cols["qz"], cols["qw"])
    assert np.allclose(np.angle(np.exp(1j * yaw)), [r[0][5] for r in ref], atol=1e-12)
    assert np.array_equal(cols["child1"], [r[1][3] for r in ref])
    assert len({len(m) for m in msgs}) > 5  # the batch really mixed lengths


def test_laser_scan_ranges_and_angles():
    rng = np.random.default_rng(1)
    msgs = []
    for i in range(300):
        n = 181 if i % 5 else 90
        r = np.round(rng.uniform(0, 8, n), 2)
        r[rng.integers(0, n, 5)] = np.inf
        msgs.append(LaserScan(timestamp=Timestamp(sec=i, nsec=int(rng.integers(0, 10 ** 9))), frame_id="laser",
                              start_angle=-1.5, end_angle=1.5 + (i % 3) * 0.1, ranges=r.tolist()).encode())
    cols = pc.decode_columns(msgs, pc.LASER_SCAN, {"a0": (4,), "a1": (5,), "sec": (1, 0, 1), "ns": (1, 0, 2)},
                             arrays={"ranges": (6,)})
    for i, m in enumerate(msgs):
        t, a0, a1, r = mcap_io.laserscan_fields(m)
        assert np.array_equal(cols["ranges"][i], r)
        assert (cols["a0"][i], cols["a1"][i]) == (a0, a1)
        assert int(cols["sec"][i]) * 1_000_000_000 + int(cols["ns"][i]) == t


def test_single_and_empty_messages():
    assert pc.decode_columns([], pc.FRAME_TRANSFORMS, P)["x"].shape == (0,)
    one = _tf(np.random.default_rng(2), 1)
    cols = pc.decode_columns([one, b""], pc.FRAME_TRANSFORMS, P)
    assert cols["x"][0] == mcap_io.frame_transforms(one)[0][3] and cols["x"][1] == 0.0


def test_strings_and_item_counts():
    rng = np.random.default_rng(3)
    msgs = [_tf(rng, i) for i in range(500)]
    cols = pc.decode_columns(msgs, pc.FRAME_TRANSFORMS, P,
                             strings={"parent0": (1, 0, 2), "child0": (1, 0, 3), "child1": (1, 1, 3)}, count=1)
    ref = [mcap_io.frame_transforms(m) for m in msgs]
    assert list(cols["child0"]) == [r[0][2] for r in ref]
    assert list(cols["parent0"]) == ["map"] * len(msgs)
    assert list(cols["child1"]) == ["laser"] * len(msgs)
    assert np.all(cols["#1"] == 2)


def test_walk_reads_an_omitted_w_as_zero():
    # A half turn written exactly, (0, 0, 1, 0): proto3 omits w = 0, so the walk's default for a
    # present rotation must be 0 (yaw π), not the identity's 1 (which would give atan2(2, -1)).
    msg = FrameTransforms(transforms=[FrameTransform(
        timestamp=Timestamp(sec=1, nsec=0), parent_frame_id="map", child_frame_id="base_link",
        translation=Vector3(x=1.0, y=2.0, z=0.0), rotation=Quaternion(x=0.0, y=0.0, z=1.0, w=0.0))]).encode()
    [(t, parent, child, x, y, yaw)] = mcap_io.frame_transforms(msg)
    assert (t, parent, child, x, y) == (1_000_000_000, "map", "base_link", 1.0, 2.0)
    assert abs(yaw) == math.pi


def test_timestamp_with_an_unknown_non_varint_field():
    # An unknown fixed32 field 3 (bytes 01 10 07 00), then seconds=3, nanos=5: the varint fast path
    # must hand over to the general walk; read as varints, those bytes would set nanos to 7.
    raw = bytes([0x1D, 0x01, 0x10, 0x07, 0x00, 0x08, 3, 0x10, 5])
    assert mcap_io.pb_timestamp_ns(memoryview(raw)) == 3_000_000_005


def test_column_wise_decoding_reads_an_omitted_w_as_zero():
    # The same half turn through ingest's column-wise decoders, /tf and /ground_truth/robot, as the
    # walk reads it (yaw π); a transform without a rotation is the identity (yaw 0) in both.
    from foxglove.messages import Pose, PoseInFrame

    from stages.ingest import decode_frame_transforms, decode_truth

    half = Quaternion(x=0.0, y=0.0, z=1.0, w=0.0)
    tf = [FrameTransforms(transforms=[FrameTransform(
        timestamp=Timestamp(sec=1, nsec=0), parent_frame_id="map", child_frame_id="base_link",
        translation=Vector3(x=1.0, y=2.0, z=0.0), rotation=q)]).encode() for q in (half, None)]
    [(_, parent, child, t, x, y, yaw)] = decode_frame_transforms(tf)
    walk = [mcap_io.frame_transforms(m)[0][5] for m in tf]
    assert (parent, child) == ("map", "base_link") and list(x) == [1.0, 1.0]
    assert walk == [math.pi, 0.0] and abs(yaw[0]) == math.pi and yaw[1] == 0.0
    truth = PoseInFrame(timestamp=Timestamp(sec=2, nsec=5), frame_id="map",
                        pose=Pose(position=Vector3(x=3.0, y=4.0, z=0.0), orientation=half)).encode()
    t, pose = decode_truth([truth])
    assert t.tolist() == [2_000_000_005] and pose[0, :2].tolist() == [3.0, 4.0] and abs(pose[0, 2]) == math.pi
