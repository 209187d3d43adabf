"""The tf tree of a ROS log, and the laser-pose source every ROS reader hands to the ScanBatcher.

A ROS log gives the laser's pose through a tree of frames (``map → odom → base_link → laser``):
each edge ``parent → child`` is either static (``/tf_static``, latched once) or dynamic (``/tf``, a
time series). The laser's pose in a fixed frame at a scan's stamp is the composition of the edges
on the path from the fixed frame to the laser frame, each dynamic edge interpolated at the stamp
(:class:`~stages.ingest.PoseTrack`: linear, no extrapolation, within the pose tolerance). A path may
go up from the fixed frame before it goes down to the laser (inverse edges are composed then).
Everything is planar: translations keep x and y, rotations keep their yaw.

:class:`LaserPoseSource` implements the pose specs of ``IngestParams.pose`` (``tf:FRAME``, a pose
topic, ``static:x,y,theta``, or the default) on top of the tree, and is what ROS readers set as
``ScanBatcher.base``.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError, ParameterError
from ..ingest import IngestParams, IngestReport, PoseTrack

FAR_FUTURE = 1 << 62  # "every scan can be resolved now" (static poses)


def norm_frame(name: str) -> str:
    """tf2 frame ids have no leading slash (ROS 1 logs often write ``/base_link``)."""
    return name.strip().lstrip("/")


def yaw_of(qx: float, qy: float, qz: float, qw: float) -> float:
    """Heading (rad) of a 3D rotation quaternion: the rotation about z."""
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


# ---------------------------------------------------------------------------------------------
# pose specs


#: frames that name a robot's body (REP 105), the laser's stand-in when the log has no transform to it
ROBOT_FRAMES = ("base_link", "base_footprint")


@dataclass(frozen=True)
class PoseSpec:
    """A parsed ``IngestParams.pose``: ``kind`` is auto, tf, topic or static."""

    kind: str
    frame: str = ""  # tf: the fixed frame ('' = the root of the laser frame's tree)
    topic: str = ""  # topic: its name (CARMEN: 'corrected' or 'odom')
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)  # static

    def __str__(self) -> str:
        if self.kind == "tf":
            return f"tf:{self.frame}" if self.frame else "tf"
        if self.kind == "static":
            return "static:" + ",".join(f"{v:g}" for v in self.pose)
        return self.topic if self.kind == "topic" else ""


def parse_pose_spec(spec: str) -> PoseSpec:
    """``''`` → auto; ``tf`` / ``tf:FRAME``; ``static`` / ``static:x,y,theta``; anything else a topic."""
    s = spec.strip()
    if not s:
        return PoseSpec("auto")
    if s == "tf" or s.startswith("tf:"):
        return PoseSpec("tf", frame=norm_frame(s[3:]))
    if s == "static":
        return PoseSpec("static")
    if s.startswith("static:"):
        parts = s[len("static:"):].split(",")
        try:
            vals = tuple(float(v) for v in parts)
        except ValueError:
            vals = ()
        if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
            raise ParameterError(f"--pose (IngestParams.pose) {spec!r}: expected static:x,y,theta (three numbers: "
                                 f"m, m, rad)")
        return PoseSpec("static", pose=vals)  # type: ignore[arg-type]
    if any(c.isspace() for c in s):
        raise ParameterError(f"--pose (IngestParams.pose) {spec!r}: expected tf:FRAME, a topic name or "
                             "static:x,y,theta")
    return PoseSpec("topic", topic=s)


# ---------------------------------------------------------------------------------------------
# planar transforms on arrays of poses (K, 3)


def compose_poses(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a ∘ b`` row by row: ``b`` expressed in ``a``'s frame, then in ``a``'s parent."""
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    out = np.empty((len(a), 3))
    out[:, 0] = a[:, 0] + c * b[:, 0] - s * b[:, 1]
    out[:, 1] = a[:, 1] + s * b[:, 0] + c * b[:, 1]
    out[:, 2] = a[:, 2] + b[:, 2]
    return out


def invert_poses(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    out = np.empty((len(a), 3))
    out[:, 0] = -(c * a[:, 0] + s * a[:, 1])
    out[:, 1] = s * a[:, 0] - c * a[:, 1]
    out[:, 2] = -a[:, 2]
    return out


def wrap(theta: np.ndarray) -> np.ndarray:
    return (theta + np.pi) % (2 * np.pi) - np.pi


# ---------------------------------------------------------------------------------------------
# the tree


class TfTree:
    """Frames and their parent edges, static or dynamic (time series).

    Each child has one parent (the first one seen; a later transform naming another parent for the
    same child is ignored and counted in :attr:`conflicts`). An edge seen on ``/tf_static`` is
    static from then on. Edges owned by a pose topic (``--pose /odom``) ignore ``/tf`` for that child.
    """

    def __init__(self) -> None:
        self.parent: dict[str, str] = {}
        self.static: dict[str, tuple[float, float, float]] = {}
        self.dynamic: dict[str, PoseTrack] = {}
        self.owner: dict[str, str] = {}
        self.conflicts = 0
        # raw child id → (raw parent id, its track's add) for the /tf edges already known: the hot path
        self.fast: dict[str, tuple[str, object]] = {}

    def add(self, t_ns: int, parent: str, child: str, pose: tuple[float, float, float], *,
            static: bool = False, source: str = "tf") -> None:
        if not child or child == parent:
            return
        own = self.owner.get(child)
        if own == "topic" and source != "topic":
            return
        old = self.parent.get(child)
        if old is None or (source == "topic" and own != "topic"):
            self.fast.clear()
            self.parent[child] = parent
            self.owner[child] = source
            self.static.pop(child, None)
            self.dynamic.pop(child, None)
        elif old != parent:
            self.conflicts += 1
            return
        if static:
            self.static[child] = pose
            if self.dynamic.pop(child, None) is not None:
                self.fast.clear()
        elif child not in self.static:
            tr = self.dynamic.get(child)
            if tr is None:
                tr = self.dynamic[child] = PoseTrack()
            tr.add(t_ns, pose)

    def add_many(self, t_ns: np.ndarray, parent: str, child: str, poses: np.ndarray, *, source: str = "tf") -> None:
        """Dynamic samples (K,) and (K, 3) of one edge, in order: :meth:`add` for each, in bulk."""
        if not len(t_ns):
            return
        self.add(int(t_ns[0]), parent, child, tuple(poses[0].tolist()), source=source)  # type: ignore[arg-type]
        tr = self.dynamic.get(child)
        if tr is None or self.parent.get(child) != parent or self.owner.get(child) != source:
            for t, pose in zip(t_ns[1:].tolist(), poses[1:].tolist()):  # static, conflicting: one by one
                self.add(t, parent, child, tuple(pose), source=source)  # type: ignore[arg-type]
            return
        t = np.asarray(t_ns[1:], dtype=np.int64)
        if not len(t):
            return
        # PoseTrack.add drops a sample older than the last one kept: the running maximum
        before = np.maximum.accumulate(np.concatenate([[tr.t[-1]], t]))[:-1]
        keep = t >= before
        tr.t.extend(t[keep].tolist())
        tr.p.extend(map(tuple, poses[1:][keep].tolist()))

    def frames(self) -> set[str]:
        return set(self.parent) | set(self.parent.values())

    def ancestors(self, frame: str) -> list[str]:
        """``[frame, its parent, ..., the root]`` (a cycle stops the walk)."""
        out, seen = [frame], {frame}
        while (p := self.parent.get(out[-1])) is not None and p not in seen:
            out.append(p)
            seen.add(p)
        return out

    def root(self, frame: str) -> str:
        return self.ancestors(frame)[-1]

    def chain(self, fixed: str, target: str) -> list[tuple[str, int]] | None:
        """The edges from ``fixed`` to ``target`` as ``(child, +1 | -1)`` (−1: traversed upwards,
        i.e. inverted), or None when the two frames are not connected."""
        if fixed == target:
            return []
        up_t, up_f = self.ancestors(target), self.ancestors(fixed)
        pos_f = {f: i for i, f in enumerate(up_f)}
        for j, fr in enumerate(up_t):
            i = pos_f.get(fr)
            if i is not None:
                return [(c, -1) for c in up_f[:i]] + [(c, 1) for c in reversed(up_t[:j])]
        return None

    def latest_ns(self, chain: list[tuple[str, int]]) -> int | None:
        """The latest stamp at which every dynamic edge of ``chain`` has a sample (None: one has none)."""
        m = FAR_FUTURE
        for child, _ in chain:
            if child in self.static:
                continue
            tr = self.dynamic.get(child)
            if tr is None or not tr.t:
                return None
            m = min(m, tr.t[-1])
        return m

    def resolve(self, chain: list[tuple[str, int]], t_ns: np.ndarray, tol_ns: int
                ) -> tuple[np.ndarray, np.ndarray]:
        """Poses (K, 3) of the chain's end in its start frame at ``t_ns`` and which were resolvable."""
        k = len(t_ns)
        out = np.zeros((k, 3))
        ok = np.ones(k, dtype=bool)
        for child, sign in chain:
            st = self.static.get(child)
            if st is not None:
                e = np.broadcast_to(np.asarray(st, dtype=np.float64), (k, 3))
            else:
                tr = self.dynamic.get(child)
                if tr is None:
                    return out, np.zeros(k, dtype=bool)
                e, o = tr.interpolate(t_ns, tol_ns)
                ok &= o
            out = compose_poses(out, invert_poses(e) if sign < 0 else e)
        out[:, 2] = wrap(out[:, 2])
        return out, ok

    def prune(self, t_ns: int) -> None:
        """Forget dynamic samples no scan at or after ``t_ns`` needs (memory stays bounded)."""
        for tr in self.dynamic.values():
            k = bisect_right(tr.t, t_ns) - 1
            if k > 0:
                del tr.t[:k]
                del tr.p[:k]


# ---------------------------------------------------------------------------------------------
# the laser's pose for the scan batcher


class LaserPoseSource:
    """The laser's pose in the fixed frame at each scan's stamp, from a pose spec (``ScanBatcher.base``).

    * ``static:x,y,theta``: that pose for every scan.
    * ``tf:FRAME``: the tf chain FRAME → … → laser frame (the scan's frame_id). With no such path at
      the end of the log: an InputError naming both frames and the frames that exist.
    * a pose topic (Odometry, PoseWithCovarianceStamped): its ``frame_id → child`` edge (the child is
      Odometry's child_frame_id, else ``params.base_frame``) replaces ``/tf``'s edge to that child; the
      rest of the chain to the laser comes from tf. With no tf path from the child to the laser, the
      laser is taken at the child's pose (warned).
    * default: tf with the root of the laser frame's tree as fixed frame when the log has a tf tree
      that reaches the laser frame, else ``static:0,0,0`` (warned).

    Decisions that depend on the tree (the default fixed frame, the fallbacks) are taken once, when
    the batcher first has ``batch_scans`` scans waiting, or at the end of the log, so the transforms
    published at the start (``/tf_static``, the first ``/tf``) are in.
    """

    def __init__(self, path: Path, params: IngestParams, report: IngestReport, *,
                 has_tf: bool | None) -> None:
        self.path, self.params, self.report = path, params, report
        self.spec = parse_pose_spec(params.pose)
        self.has_tf = has_tf  # None: not known before reading
        self.tree = TfTree()
        self._names: dict[str, str] = {}  # frame id → normalised
        self.laser = ""
        self.tf_seen = False
        self.topic_frame = ""
        self.topic_child = ""
        self.mode = ""  # '', static, tf (tf and topic specs both resolve through the tree)
        self.fixed = ""
        self.target = ""
        self.chain: list[tuple[str, int]] | None = None
        self.static_pose = np.zeros(3)
        if self.spec.kind == "static":
            self._set_static(self.spec.pose)
        elif self.spec.kind == "auto" and has_tf is False:
            self._set_static((0.0, 0.0, 0.0), f"no {params.tf_topic} in the log: the laser is taken as fixed at "
                                              "static:0,0,0 (choose with --pose; for opal run, [ingest] pose in "
                                              "--params)")

    # feeding ------------------------------------------------------------------------------------

    def set_laser_frame(self, frame: str) -> None:
        if not self.laser:
            self.laser = norm_frame(frame) or norm_frame(self.params.laser_frame)

    def add_transforms(self, transforms: list[tuple[int, str, str, float, float, float]], static: bool) -> None:
        self.tf_seen = True
        add, names, fast = self.tree.add, self._names, self.tree.fast
        for t_ns, parent, child, x, y, yaw in transforms:
            if not static:
                f = fast.get(child)
                if f is not None and f[0] == parent:  # a known dynamic edge: straight to its track
                    f[1](t_ns, (x, y, yaw))
                    continue
            p = names.get(parent)
            if p is None:
                p = names[parent] = norm_frame(parent)
            c = names.get(child)
            if c is None:
                c = names[child] = norm_frame(child)
            add(t_ns, p, c, (x, y, yaw), static=static)
            if not static and (tr := self.tree.dynamic.get(c)) is not None and self.tree.owner.get(c) == "tf" \
                    and self.tree.parent.get(c) == p:
                fast[child] = (parent, tr.add)

    def add_transform_arrays(self, t_ns: np.ndarray, parent: str, child: str, poses: np.ndarray) -> None:
        """Many /tf samples of one edge at once (a batch-decoded /tf)."""
        self.tf_seen = True
        self.tree.add_many(t_ns, norm_frame(parent), norm_frame(child), poses)

    def add_topic_pose(self, t_ns: int, frame: str, child: str, pose: tuple[float, float, float]) -> None:
        frame = norm_frame(frame)
        child = norm_frame(child) or norm_frame(self.params.base_frame)
        if not self.topic_frame:
            self.topic_frame, self.topic_child = frame, child
        elif (frame, child) != (self.topic_frame, self.topic_child):
            return  # a pose topic is one edge
        self.tree.add(t_ns, frame, child, pose, source="topic")

    # the ScanBatcher interface --------------------------------------------------------------------

    def latest_ns(self) -> int | None:
        if not self.mode:
            self._decide(final=False)
            if not self.mode:
                return None
        if self.mode == "static":
            return FAR_FUTURE
        assert self.chain is not None
        return self.tree.latest_ns(self.chain)

    def interpolate(self, t_ns: np.ndarray, tol_ns: int) -> tuple[np.ndarray, np.ndarray]:
        if self.mode == "static":
            return np.tile(self.static_pose, (len(t_ns), 1)), np.ones(len(t_ns), dtype=bool)
        if self.chain is None:
            return np.full((len(t_ns), 3), np.nan), np.zeros(len(t_ns), dtype=bool)
        out = self.tree.resolve(self.chain, t_ns, tol_ns)
        if len(t_ns):
            self.tree.prune(int(np.max(t_ns)))
        return out

    def finish(self) -> None:
        """Before the batcher's final poll: take the pending decisions, or raise."""
        if not self.mode:
            self._decide(final=True)

    # decisions ------------------------------------------------------------------------------------

    def _set_static(self, pose: tuple[float, float, float], note: str = "") -> None:
        self.mode = "static"
        self.static_pose = np.asarray(pose, dtype=np.float64)
        self.report.pose_source = str(PoseSpec("static", pose=pose))
        if note:
            self.report.notes.append(note)

    def _set_chain(self, fixed: str, target: str, chain: list[tuple[str, int]], label: str) -> None:
        self.mode, self.fixed, self.target, self.chain = "tf", fixed, target, chain
        self.report.pose_source = label

    def _frames_there(self) -> str:
        return ", ".join(sorted(self.tree.frames())) or "none"

    def _decide(self, final: bool) -> None:
        kind, tree, laser = self.spec.kind, self.tree, self.laser
        tf = self.params.tf_topic
        if not laser:
            if final:  # no scan at all: the reader reports that; any pose will do
                self._set_static((0.0, 0.0, 0.0))
            return
        if kind == "tf":
            fixed = self.spec.frame or (tree.root(laser) if laser in tree.frames() else "")
            chain = tree.chain(fixed, laser) if fixed and laser in tree.frames() else None
            if chain is not None and (chain or fixed == laser):
                self._set_chain(fixed, laser, chain, f"tf:{fixed}")
            elif final:
                if not self.tf_seen:
                    raise InputError(f"{self.path}: --pose {self.params.pose}: the log has no transforms on "
                                     f"{tf} or {self.params.tf_static_topic}")
                raise InputError(f"{self.path}: no tf path from frame {fixed or '(root)'!r} to the laser frame "
                                 f"{laser!r}; frames there: {self._frames_there()}")
            return
        if kind == "topic":
            if not self.topic_frame:
                if final:
                    raise InputError(f"{self.path}: pose topic {self.spec.topic} has no message")
                return
            chain = tree.chain(self.topic_frame, laser)
            if chain is not None and laser in tree.frames():
                self._set_chain(self.topic_frame, laser, chain, self.spec.topic)
                return
            # the laser is not connected to the pose topic's child: take it at the child's pose
            chain = tree.chain(self.topic_frame, self.topic_child)
            assert chain is not None
            self._set_chain(self.topic_frame, self.topic_child, chain, self.spec.topic)
            self.report.notes.append(
                f"no tf path from {self.topic_child!r} (the pose of {self.spec.topic}) to the laser frame "
                f"{laser!r}: the laser is taken at {self.topic_child!r}'s pose; frames there: {self._frames_there()}")
            return
        # auto
        if laser in tree.frames() and tree.root(laser) != laser:
            root = tree.root(laser)
            chain = tree.chain(root, laser)
            assert chain is not None
            self._set_chain(root, laser, chain, f"tf:{root}")
        elif not self.tf_seen and (final or self.has_tf is not True):
            where = "in the log" if final else f"before the first {self.params.batch_scans} scans"
            self._set_static((0.0, 0.0, 0.0), f"no {tf} {where}: the laser is taken as fixed at static:0,0,0 "
                                              f"(choose with --pose; for opal run, [ingest] pose in --params)")
        elif final and (base := next((b for b in ROBOT_FRAMES if b in tree.frames() and tree.root(b) != b
                                      and tree.root(b) not in ROBOT_FRAMES), None)):
            # the robot's pose without the laser's mount (no base_link → laser transform): the laser is
            # taken at the robot's pose, as with a pose topic, rather than fixed at the origin (only from a
            # fixed frame: base_footprint → base_link alone is the robot's own, and constant)
            root = tree.root(base)
            chain = tree.chain(root, base)
            assert chain is not None
            self._set_chain(root, base, chain, f"tf:{root}")
            self.report.notes.append(
                f"no tf path from {base!r} to the laser frame {laser!r}: the laser is taken at {base!r}'s pose "
                f"(frames there: {self._frames_there()})")
        elif final:
            self._set_static((0.0, 0.0, 0.0),
                             f"the tf tree has no path to the laser frame {laser!r} (frames there: "
                             f"{self._frames_there()}): the laser is taken as fixed at static:0,0,0")
