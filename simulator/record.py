"""Record a simulation as an MCAP log that the Foxglove app opens as it is.

Topics (all with Foxglove's well-known protobuf schemas unless said otherwise):

==========================  ===========================  =========================================
topic                       schema                       content
==========================  ===========================  =========================================
``/scan``                   foxglove.LaserScan           frame ``laser``; ranges in m, +inf = none
``/tf``                     foxglove.FrameTransforms     map→base_link (as localised), base_link→laser
``/ground_truth/robot``     foxglove.PoseInFrame         the robot's true base pose in ``map``
``/ground_truth/objects``   foxglove.SceneUpdate         one entity per object / pedestrian, sent
                                                         when it appears, moves or leaves
``/ground_truth/beam_labels`` opal.BeamLabels (protobuf) per scan: the entity id each beam hit
``/cmd``                    JSON schema                  motor command issued and command active
``/bumper``                 JSON schema                  whether the front bumper is pressed
``/events``                 JSON schema                  world edits: object placed, moved, removed
==========================  ===========================  =========================================

An MCAP metadata record ``opal`` holds the scenario, seed, parameters and opal version; the
``/scan`` channel's metadata holds the laser's ``range_min`` / ``range_max`` (foxglove.LaserScan
has no field for them).

Entity ids in beam labels: ``0`` static world, ``-1`` no return, ``k >= 1`` the SceneUpdate entity
whose ``id`` is ``str(k)``. Each entity's metadata has ``kind`` (object, pedestrian), ``name`` and its
body pose ``x``, ``y``, ``theta`` (m, rad) so ground truth can be read without geometry.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
from foxglove import Channel, Context, Schema
from foxglove.channels import (FrameTransformsChannel, LaserScanChannel, PoseInFrameChannel,
                               SceneUpdateChannel)
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from foxglove.messages import (Color, CylinderPrimitive, Duration, FrameTransform, FrameTransforms,
                               KeyValuePair, LaserScan, LinePrimitive, LinePrimitiveLineType, Point3,
                               Pose, PoseInFrame, Quaternion, SceneEntity, SceneEntityDeletion,
                               SceneUpdate, TextPrimitive, Timestamp, Vector3)

from stages.mcap_io import close_foxglove

BEAM_LABELS_SCHEMA_NAME = "opal.BeamLabels"


def _beam_labels_descriptor() -> bytes:
    """FileDescriptorSet of ``message BeamLabels { fixed64 scan_time_ns = 1; repeated sfixed32
    labels = 2 [packed]; }``: fixed-width fields so readers can take the array in one slice."""
    from google.protobuf import descriptor_pb2

    fds = descriptor_pb2.FileDescriptorSet()
    fd = fds.file.add(name="opal/BeamLabels.proto", package="opal", syntax="proto3")
    msg = fd.message_type.add(name="BeamLabels")
    F = descriptor_pb2.FieldDescriptorProto
    msg.field.add(name="scan_time_ns", number=1, type=F.TYPE_FIXED64, label=F.LABEL_OPTIONAL)
    msg.field.add(name="labels", number=2, type=F.TYPE_SFIXED32, label=F.LABEL_REPEATED)
    return fds.SerializeToString()


def encode_beam_labels(scan_time_ns: int, labels: np.ndarray) -> bytes:
    """Wire bytes of an opal.BeamLabels message."""
    body = np.ascontiguousarray(labels, dtype="<i4").tobytes()
    return b"\x09" + struct.pack("<Q", scan_time_ns) + b"\x12" + _varint(len(body)) + body


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def timestamp(t_ns: int) -> Timestamp:
    return Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)


def quat_z(theta: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def pose_msg(x: float, y: float, theta: float, z: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=quat_z(theta))


@dataclass
class EntityState:
    """An entity of the ground-truth scene at one time."""

    entity_id: int
    kind: str                     # "object" | "pedestrian"
    name: str                     # catalogue name, or "pedestrian-3"
    pose: tuple[float, float, float]
    outline: np.ndarray | None = None   # (K, 2) closed outline in the body frame (objects)
    legs: np.ndarray | None = None      # (2, 2) leg centres in the map frame (pedestrians)
    leg_radius: float = 0.0


_KIND_COLOR = {"object": Color(r=0.1, g=0.5, b=0.9, a=1.0), "pedestrian": Color(r=0.9, g=0.4, b=0.1, a=1.0)}


def scene_entity(t_ns: int, e: EntityState) -> SceneEntity:
    x, y, th = e.pose
    md = [KeyValuePair(key="kind", value=e.kind), KeyValuePair(key="name", value=e.name),
          KeyValuePair(key="x", value=repr(float(x))), KeyValuePair(key="y", value=repr(float(y))),
          KeyValuePair(key="theta", value=repr(float(th)))]
    color = _KIND_COLOR.get(e.kind, Color(r=0.5, g=0.5, b=0.5, a=1.0))
    lines, cylinders = [], []
    if e.outline is not None:
        pts = [Point3(x=float(p[0]), y=float(p[1]), z=0.4) for p in e.outline]
        lines.append(LinePrimitive(type=LinePrimitiveLineType.LineLoop, pose=pose_msg(x, y, th),
                                   thickness=0.02, points=pts, color=color))
    if e.legs is not None:
        d = 2 * e.leg_radius
        for lx, ly in e.legs:
            cylinders.append(CylinderPrimitive(pose=pose_msg(float(lx), float(ly), 0.0, 0.4),
                                               size=Vector3(x=d, y=d, z=0.8), color=color))
    text = TextPrimitive(pose=pose_msg(x, y, 0.0, 0.9), billboard=True, font_size=12.0,
                         scale_invariant=True, color=color, text=f"{e.name} #{e.entity_id}")
    return SceneEntity(timestamp=timestamp(t_ns), frame_id="map", id=str(e.entity_id),
                       lifetime=Duration(sec=0, nsec=0), metadata=md, lines=lines, cylinders=cylinders,
                       texts=[text])


class LogWriter:
    """Writes one simulated log. Use as a context manager around the simulation loop.

    The file is written at ``path`` (the caller renames it into place: see
    :func:`stages.artifacts.atomic_path`). A private foxglove :class:`Context` keeps concurrent
    simulations in one process from sharing channels.
    """

    def __init__(self, path: str | Path, *, laser_meta: dict[str, float], metadata: dict[str, Any]) -> None:
        self._ctx = Context()
        # 64 KiB chunks (not the default 1 MiB): a log cut off mid-write loses at most a few seconds
        opts = MCAPWriteOptions(compression=MCAPCompression.Zstd, compression_threads=0, chunk_size=64 * 1024)
        self._writer = foxglove.open_mcap(str(path), context=self._ctx, writer_options=opts)
        ctx = self._ctx
        self._scan = LaserScanChannel("/scan", context=ctx,
                                      metadata={k: repr(float(v)) for k, v in laser_meta.items()})
        self._tf = FrameTransformsChannel("/tf", context=ctx)
        self._truth = PoseInFrameChannel("/ground_truth/robot", context=ctx)
        self._objects = SceneUpdateChannel("/ground_truth/objects", context=ctx)
        self._labels = Channel("/ground_truth/beam_labels", context=ctx, message_encoding="protobuf",
                               schema=Schema(name=BEAM_LABELS_SCHEMA_NAME, encoding="protobuf",
                                             data=_beam_labels_descriptor()))
        self._cmd = Channel("/cmd", context=ctx, schema={
            "title": "opal.MotorCommand", "type": "object",
            "properties": {"v": {"type": "number", "description": "issued drive speed, m/s"},
                           "w": {"type": "number", "description": "issued turn rate, rad/s"},
                           "active_v": {"type": "number", "description": "drive speed in effect after latency, m/s"},
                           "active_w": {"type": "number", "description": "turn rate in effect after latency, rad/s"}}})
        self._bumper = Channel("/bumper", context=ctx, schema={
            "title": "opal.Bumper", "type": "object",
            "properties": {"pressed": {"type": "boolean"}}})
        self._events = Channel("/events", context=ctx, schema={
            "title": "opal.WorldEvent", "type": "object",
            "properties": {"event": {"type": "string", "description": "place, remove, move, teleport_robot"},
                           "entity_id": {"type": "integer"}, "label": {"type": "string"},
                           "pose": {"type": "array", "items": {"type": "number"}}}})
        self._meta = {k: v if isinstance(v, str) else json.dumps(v, sort_keys=True, default=str)
                      for k, v in metadata.items()}
        self._identity = pose_msg(0.0, 0.0, 0.0)

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        writer, self._writer = self._writer, None
        if writer is not None:
            close_foxglove(writer, lambda: writer.write_metadata("opal", self._meta))

    def scan(self, t_ns: int, angle_min: float, angle_max: float, ranges: np.ndarray, labels: np.ndarray) -> None:
        self._scan.log(LaserScan(timestamp=timestamp(t_ns), frame_id="laser", pose=self._identity,
                                 start_angle=angle_min, end_angle=angle_max,
                                 ranges=np.asarray(ranges, dtype=np.float64).tolist()), log_time=t_ns)
        self._labels.log(encode_beam_labels(t_ns, labels), log_time=t_ns)

    def tf(self, t_ns: int, base: tuple[float, float, float], mount: tuple[float, float, float]) -> None:
        ts = timestamp(t_ns)
        self._tf.log(FrameTransforms(transforms=[
            FrameTransform(timestamp=ts, parent_frame_id="map", child_frame_id="base_link",
                           translation=Vector3(x=base[0], y=base[1], z=0.0), rotation=quat_z(base[2])),
            FrameTransform(timestamp=ts, parent_frame_id="base_link", child_frame_id="laser",
                           translation=Vector3(x=mount[0], y=mount[1], z=0.4), rotation=quat_z(mount[2])),
        ]), log_time=t_ns)

    def truth(self, t_ns: int, base: tuple[float, float, float]) -> None:
        self._truth.log(PoseInFrame(timestamp=timestamp(t_ns), frame_id="map", pose=pose_msg(*base)),
                        log_time=t_ns)

    def entities(self, t_ns: int, changed: list[EntityState], removed: list[int]) -> None:
        if not changed and not removed:
            return
        self._objects.log(SceneUpdate(
            deletions=[SceneEntityDeletion(timestamp=timestamp(t_ns), id=str(i)) for i in removed],
            entities=[scene_entity(t_ns, e) for e in changed]), log_time=t_ns)

    def command(self, t_ns: int, v: float, w: float, active_v: float, active_w: float) -> None:
        self._cmd.log({"v": v, "w": w, "active_v": active_v, "active_w": active_w}, log_time=t_ns)

    def event(self, t_ns: int, event: dict[str, Any]) -> None:
        """A world edit made by the scenario's experimenter (an object placed, moved, removed)."""
        self._events.log(event, log_time=t_ns)

    def bumper(self, t_ns: int, pressed: bool) -> None:
        self._bumper.log({"pressed": bool(pressed)}, log_time=t_ns)
