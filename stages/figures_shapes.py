"""Figures of shape learning and classification redrawn from our artifacts (matplotlib, Agg, PNG).

:func:`fig_4_3` — Fig. 4.3, the perceptual shape model: the snapshots a model accumulated, each
with its own symbol and a colour for its time, in the map frame; snapshots removed as incompatible
drawn faint; the viewing direction of each added snapshot; and the model's standard shape image.

:func:`fig_4_4` — Fig. 4.4, object classification: the standard shape image of every learned
class's prototype, snapshots in different colours, with the class id and member count.

:func:`fig_4_5` — Fig. 4.5(d), the scene description: static map, observer, amorphous moving
objects with their paths, classified objects drawn by their model's convex hull and class name;
:func:`write_scene_overlay` writes the same scene as ``foxglove.SceneUpdate`` messages over the log.

Figures are drawn on a bare :class:`matplotlib.figure.Figure` (no pyplot state) and written
atomically.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.compute as pc

from .artifacts import artifact_file, atomic_path, check_destination, read_parquet, read_table
from .errors import InputError
from .figures import new_figure, save_png
from .perceive_shapes import (SHAPE_EVENTS_FILE, SHAPES_FILE, SNAPSHOT_INPUT_SCHEMA, SNAPSHOTS_FILE, TRACKS_FILE,
                              TRACKS_INPUT_SCHEMA, image_snapshots, read_shape_events, read_shapes, shown_ids)

_MARKERS = ("o", "s", "^", "v", "D", "P", "X", "<", ">", "*", "h", "p")


def check_figure_tracker(folder: str | Path, tracker_id: int) -> None:
    """Raise :class:`InputError` naming ``tracks.parquet`` unless tracker ``tracker_id`` is in it:
    cheap (one column), so ``opal learn-shapes --figure --tracker`` checks it before the work."""
    path = Path(folder) / TRACKS_FILE
    ids = read_table(path, TRACKS_INPUT_SCHEMA, "tracks", columns=["tracker_id"])["tracker_id"].to_pylist()
    if tracker_id not in ids:
        raise InputError(f"{path}: no tracker {tracker_id}; trackers: {shown_ids(ids)}")


def pick_model(shapes: dict[str, list[Any]], tracker_id: int | None = None) -> int:
    """The row of the model to draw: of ``tracker_id`` (or of every tracker), the complete model
    with the most snapshots (complete at its end, or once: ``lost_complete_ns`` ≥ 0), else the model
    with the most snapshots."""
    rows = list(range(len(shapes["model_id"])))
    if tracker_id is not None:
        rows = [i for i in rows if shapes["tracker_id"][i] == tracker_id]
        if not rows:
            raise InputError(f"no shape model of tracker {tracker_id}; trackers with models: "
                             f"{shown_ids(shapes['tracker_id'])}")
    if not rows:
        raise InputError("no shape models to draw")
    return max(rows, key=lambda i: (bool(shapes["complete"][i]) or shapes["lost_complete_ns"][i] >= 0,
                                    shapes["n_snapshots"][i], -shapes["model_id"][i]))


def plot_shape_model(ax_map: Any, ax_image: Any, added: list[tuple[np.ndarray, float, float | None]],
                     removed: list[np.ndarray], image: list[np.ndarray], title: str = "") -> None:
    """Draw one shape model: ``added`` = (points (N, 2) map frame, time s, viewing bearing rad or
    None) per snapshot in the order added; ``removed``: points of snapshots removed as
    incompatible; ``image``: the standard-image snapshots."""
    from matplotlib import colormaps

    cmap = colormaps["viridis"]
    times = [t for _, t, _ in added] or [0.0]
    t0, t1 = min(times), max(times)
    for pts in removed:
        ax_map.plot(pts[:, 0], pts[:, 1], "x", color="0.75", ms=3, lw=0)
    allp = np.concatenate([p for p, _, _ in added]) if added else np.zeros((0, 2))
    centre = allp.mean(axis=0) if len(allp) else np.zeros(2)
    reach = float(np.max(np.linalg.norm(allp - centre, axis=1))) if len(allp) else 0.5
    for k, (pts, t, bearing) in enumerate(added):
        c = cmap((t - t0) / (t1 - t0) if t1 > t0 else 0.5)
        ax_map.plot(pts[:, 0], pts[:, 1], _MARKERS[k % len(_MARKERS)], color=c, ms=3.5, mfc="none", lw=0,
                    label=f"{t:.1f} s" if k < 12 else None)
        if bearing is not None and math.isfinite(bearing):
            d = np.array([math.cos(bearing), math.sin(bearing)])
            ax_map.annotate("", xy=centre + d * reach * 1.35, xytext=centre + d * reach * 1.1,
                            arrowprops={"arrowstyle": "<-", "color": c, "lw": 0.8})
    ax_map.set_aspect("equal")
    ax_map.set_xlabel("x (m, map)")
    ax_map.set_ylabel("y (m, map)")
    ax_map.set_title(title or "snapshots added to the shape model")
    if added:
        ax_map.legend(fontsize=6, loc="upper right", title="added at", title_fontsize=6, markerscale=1.2)
    for k, pts in enumerate(image):
        ax_image.plot(pts[:, 0], pts[:, 1], ".", ms=2, color=cmap(k / max(1, len(image) - 1)))
    ax_image.axhline(0, color="0.85", lw=0.5)
    ax_image.axvline(0, color="0.85", lw=0.5)
    ax_image.set_aspect("equal")
    ax_image.set_xlabel("x (m)")
    ax_image.set_ylabel("y (m)")
    ax_image.set_title("standard shape image")


def fig_4_3(folder: str | Path, path: str | Path, tracker_id: int | None = None, *,
            force: bool = True) -> dict[str, Any]:
    """Draw Fig. 4.3 (the incremental shape model of one tracker) from a folder holding
    ``shapes.parquet``, ``shape_events.parquet`` and ``snapshots.parquet``; write it to ``path``.

    ``tracker_id``: whose model (default: the complete model with the most snapshots). Returns
    what was drawn (model, tracker, snapshots added and removed).
    """
    d = Path(folder)
    out = check_destination(path, force)
    shapes = read_shapes(d / SHAPES_FILE).to_pydict()
    try:
        i = pick_model(shapes, tracker_id)
    except InputError as err:
        raise InputError(f"{d / SHAPES_FILE}: {err}") from err
    mid = shapes["model_id"][i]
    ev = read_shape_events(d / SHAPE_EVENTS_FILE)
    ev = ev.filter(pc.equal(ev["model_id"], mid)).to_pydict()
    snaps = read_table(d / SNAPSHOTS_FILE, SNAPSHOT_INPUT_SCHEMA, "snapshots").to_pydict()
    where = {sid: k for k, sid in enumerate(snaps["snapshot_id"])}
    t_first = shapes["start_ns"][i]
    bearings = dict(zip(shapes["snapshot_ids"][i], shapes["snapshot_bearings"][i]))

    def pts(sid: int) -> np.ndarray:
        k = where.get(sid)
        if k is None:
            raise InputError(f"{d / SNAPSHOTS_FILE}: no snapshot {sid} (named by {d / SHAPE_EVENTS_FILE})")
        return np.c_[snaps["xs"][k], snaps["ys"][k]]

    added, removed = [], []
    for sid, kind, t in zip(ev["snapshot_id"], ev["event"], ev["time_ns"]):
        if kind == "added":
            added.append((pts(sid), (t - t_first) / 1e9, bearings.get(sid)))
        elif kind == "removed-incompatible":
            removed.append(pts(sid))
    fig = new_figure(11, 5)
    ax1, ax2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    if shapes["complete"][i]:
        state = "complete"
    elif shapes["lost_complete_ns"][i] >= 0:
        state = (f"complete until {(shapes['lost_complete_ns'][i] - t_first) / 1e9:.1f} s, then incomplete (classified "
                 "by that state)")
    else:
        state = "incomplete (amorphous)"
    plot_shape_model(ax1, ax2, added, removed, image_snapshots({k: shapes[k][i] for k in shapes}),
                     f"tracker {shapes['tracker_id'][i]}, model {mid}: {len(added)} snapshots added, "
                     f"{len(removed)} removed; {state}")
    fig.suptitle("Fig. 4.3: perceptual shape model", fontsize=10)
    fig.tight_layout()
    save_png(fig, out)
    return {"model_id": mid, "tracker_id": shapes["tracker_id"][i], "added": len(added), "removed": len(removed),
            "complete": bool(shapes["complete"][i])}


def plot_classes(fig: Any, classes: dict[str, list[Any]]) -> None:
    """One panel per class: the prototype's standard image, on a common scale."""
    from matplotlib import colormaps

    n = len(classes["class_id"])
    cols = min(4, max(1, n))
    rows = max(1, math.ceil(n / cols))
    lim = 0.05 + max([max(np.abs(classes["xs"][k]).max(initial=0), np.abs(classes["ys"][k]).max(initial=0))
                      for k in range(n)] or [0.5])
    cmap = colormaps["viridis"]
    for k in range(n):
        ax = fig.add_subplot(rows, cols, k + 1)
        snaps = image_snapshots({"xs": classes["xs"][k], "ys": classes["ys"][k],
                                 "snapshot_sizes": classes["snapshot_sizes"][k]})
        for j, p in enumerate(snaps):
            ax.plot(p[:, 0], p[:, 1], ".", ms=2, color=cmap(j / max(1, len(snaps) - 1)))
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_aspect("equal")
        ax.set_title(f"class {classes['class_id'][k]}: {classes['n_members'][k]} member(s)", fontsize=8)
        ax.tick_params(labelsize=6)
    if n == 0:
        ax = fig.add_subplot(1, 1, 1)
        ax.text(0.5, 0.5, "no classes", ha="center", va="center")
        ax.set_axis_off()


def fig_4_4(classes_file: str | Path, path: str | Path, *, force: bool = True) -> int:
    """Draw Fig. 4.4 (the standard shape images of the learned classes) from a classes artifact;
    write it to ``path``. Returns the number of classes drawn."""
    from .classify import CLASSES_SCHEMA

    out = check_destination(path, force)
    classes = read_table(classes_file, CLASSES_SCHEMA, "classes").to_pydict()
    n = len(classes["class_id"])
    cols = min(4, max(1, n))
    # at least 6.5 in wide: the title fits with one class or none (it was cut at 3 in)
    fig = new_figure(max(3.0 * cols, 6.5), 3.0 * max(1, math.ceil(n / cols)) + 0.4)
    plot_classes(fig, classes)
    fig.suptitle("Fig. 4.4: standard shape images of the learned classes (m)", fontsize=10)
    fig.tight_layout()
    save_png(fig, out)
    return n


class SceneData:
    """What the scene description (Fig. 4.5(d)) is made of, read once from a folder holding the
    discovery artifacts (``grid.parquet``, ``snapshots.parquet``, ``tracks.parquet``),
    ``shapes.parquet``, ``assignments.parquet`` and the scan table."""

    def __init__(self, folder: str | Path) -> None:
        import pyarrow as pa

        from .classify import ASSIGNMENTS_FILE, read_assignments
        from .perceive_shapes import scans_path
        from .track import read_tracks

        d = Path(folder)
        for f in (artifact_file("grid"), SNAPSHOTS_FILE, artifact_file("tracks"), SHAPES_FILE, ASSIGNMENTS_FILE):
            if not (d / f).exists():
                raise InputError(f"{d / f}: no such file (the scene needs the discovery, shape and class artifacts)")
        gcols = ["resolution", "origin_x", "origin_y", "rows", "cols", "labels"]
        try:
            g = read_parquet(d / artifact_file("grid"), columns=gcols).to_pylist()[0]
        except (KeyError, IndexError, pa.ArrowInvalid) as err:
            raise InputError(f"{d / 'grid.parquet'}: not a grid table with {', '.join(gcols)} ({err})") from err
        self.labels = np.asarray(g["labels"]).reshape(int(g["rows"]), int(g["cols"]))
        self.res, self.ox, self.oy = float(g["resolution"]), float(g["origin_x"]), float(g["origin_y"])
        self.scans = read_parquet(scans_path(d), columns=["time_ns", "pose_x", "pose_y", "pose_theta"]).to_pydict()
        if not self.scans["time_ns"]:
            raise InputError(f"{scans_path(d)}: no scans")
        self.t0 = int(self.scans["time_ns"][0])
        self.scan_t = np.asarray(self.scans["time_ns"], dtype=np.int64)
        tracks = read_tracks(d).to_pydict()
        snaps = read_table(d / SNAPSHOTS_FILE, SNAPSHOT_INPUT_SCHEMA, "snapshots").to_pydict()
        self.shapes = read_shapes(d / SHAPES_FILE).to_pydict()
        asg = read_assignments(d / ASSIGNMENTS_FILE).to_pydict()
        self.classified = {tid: (cid, mid, t) for tid, cid, mid, t in zip(asg["tracker_id"], asg["class_id"],
                                                                           asg["model_id"], asg["time_ns"]) if cid >= 0}
        self.row_of_model = {mid: k for k, mid in enumerate(self.shapes["model_id"])}
        where = {sid: k for k, sid in enumerate(snaps["snapshot_id"])}
        self.track_t = np.asarray(tracks["time_ns"], dtype=np.int64)
        self.track_id = np.asarray(tracks["tracker_id"], dtype=np.int64)
        rows = [where.get(sid, -1) for sid in tracks["snapshot_id"]]
        self.points = [np.c_[snaps["xs"][k], snaps["ys"][k]] if k >= 0 else np.zeros((0, 2)) for k in rows]
        self._hulls: dict[int, np.ndarray] = {}

    def hull(self, model_id: int) -> np.ndarray:
        """The convex hull (K, 2, map frame, m) of a model's points."""
        if model_id not in self._hulls:
            from scipy.spatial import ConvexHull, QhullError

            from .perceive_shapes import StandardImage

            i = self.row_of_model[model_id]
            sh = self.shapes
            im = StandardImage([], sh["rotation"][i], sh["tx"][i], sh["ty"][i], sh["radius"][i])
            p = im.invert(np.c_[sh["xs"][i], sh["ys"][i]])
            try:
                self._hulls[model_id] = p[ConvexHull(p).vertices] if len(p) >= 3 else p
            except QhullError:
                self._hulls[model_id] = p
        return self._hulls[model_id]

    def scene(self, t_ns: int, trail_s: float = 10.0, window_s: float = 0.5) -> dict[str, Any]:
        """The scene at ``t_ns``: ``observer`` (x, y, θ of the laser at the nearest scan),
        ``classified`` [(tracker, class, hull (K, 2))] and ``amorphous`` [(tracker, path (P, 2),
        current points (N, 2))], of the trackers holding a snapshot within ``window_s`` of it."""
        k = int(np.argmin(np.abs(self.scan_t - t_ns)))
        out: dict[str, Any] = {"observer": (self.scans["pose_x"][k], self.scans["pose_y"][k],
                                            self.scans["pose_theta"][k]), "classified": [], "amorphous": []}
        sel = np.flatnonzero((self.track_t >= t_ns - int(trail_s * 1e9)) & (self.track_t <= t_ns + int(window_s * 1e9)))
        for tid in np.unique(self.track_id[sel]).tolist():
            rows = sel[self.track_id[sel] == tid]
            rows = rows[np.argsort(self.track_t[rows])]
            if abs(int(self.track_t[rows[-1]]) - t_ns) > int(window_s * 1e9):
                continue
            cls = self.classified.get(tid)
            if cls is not None and cls[2] <= t_ns and cls[1] in self.row_of_model:
                out["classified"].append((tid, cls[0], self.hull(cls[1])))
                continue
            path = np.array([self.points[r].mean(axis=0) for r in rows if len(self.points[r])])
            if len(path):
                out["amorphous"].append((tid, path, self.points[rows[-1]]))
        return out


def fig_4_5(folder: str | Path, path: str | Path, t_s: float | None = None, *, trail_s: float = 10.0,
            window_s: float = 0.5, force: bool = True) -> dict[str, Any]:
    """Draw Fig. 4.5(d), the scene description at ``t_s`` seconds into the log (default: when the
    last tracker was classified, else the last tracked scan), from a folder holding the discovery,
    shape and class artifacts (:class:`SceneData`): the static map (the final grid's permanent
    cells), the observer (▷ at the laser's pose), amorphous objects (their readings and their path
    over the last ``trail_s`` s), and classified objects drawn by the convex hull of their
    classified model with the class name. Trackers holding a snapshot within ``window_s`` of
    ``t_s`` are drawn. Returns counts of what was drawn.
    """
    out = check_destination(path, force)
    sd = SceneData(folder)
    if t_s is None:
        t_ns = max((t for _, _, t in sd.classified.values()), default=int(sd.track_t.max(initial=sd.t0)))
    else:
        t_ns = sd.t0 + int(t_s * 1e9)
    sc = sd.scene(int(t_ns), trail_s, window_s)
    fig = new_figure(8, 6.5)
    ax = fig.add_subplot(1, 1, 1)
    labels, res_m, ox, oy = sd.labels, sd.res, sd.ox, sd.oy
    perm = np.where(labels == 1, 1.0, np.nan)       # 1 = permanent (stages.individuate)
    ax.imshow(perm, origin="lower", cmap="Greys", vmin=0, vmax=1.6, interpolation="nearest",
              extent=(ox, ox + labels.shape[1] * res_m, oy, oy + labels.shape[0] * res_m))
    x, y, th = sc["observer"]
    ax.plot([x], [y], marker=(3, 0, math.degrees(th) - 90), ms=14, color="tab:blue", ls="none")
    for _tid, cid, h in sc["classified"]:
        ax.fill(h[:, 0], h[:, 1], color="tab:green", alpha=0.35, ec="tab:green", lw=1.5)
        ax.annotate(f"class {cid}", h.mean(axis=0), textcoords="offset points", xytext=(8, 8), fontsize=8)
    for tid, path_xy, pts in sc["amorphous"]:
        ax.plot(path_xy[:, 0], path_xy[:, 1], "-", color="tab:orange", lw=1)
        ax.plot(pts[:, 0], pts[:, 1], ".", color="tab:orange", ms=3)
        ax.annotate(f"τ{tid}", path_xy[-1], textcoords="offset points", xytext=(6, -10), fontsize=7,
                    color="tab:orange")
    ii, jj = np.nonzero(labels == 1)
    if len(ii):
        ax.set_xlim(ox + jj.min() * res_m - 0.5, ox + (jj.max() + 1) * res_m + 0.5)
        ax.set_ylim(oy + ii.min() * res_m - 0.5, oy + (ii.max() + 1) * res_m + 0.5)
    drawn = {"classified": len(sc["classified"]), "amorphous": len(sc["amorphous"]), "t_s": (t_ns - sd.t0) / 1e9}
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"Fig. 4.5(d): scene at {drawn['t_s']:.1f} s — static map, observer ▷, amorphous objects "
                 f"(paths), classified objects (model hull)", fontsize=8)
    fig.tight_layout()
    save_png(fig, out)
    return drawn


def write_scene_overlay(folder: str | Path, out: str | Path, *, every_s: float = 0.5, trail_s: float = 10.0,
                        force: bool = False) -> int:
    """The scene description (Fig. 4.5(d)) as a Foxglove overlay MCAP; returns the messages written.

    Topic ``/opal/scene`` (foxglove.SceneUpdate), one message every ``every_s`` s of the log, at
    that time, frame ``map``: entity ``object-K`` per classified tracker (its model's convex hull,
    a LineLoop, and the text ``class C``), ``amorphous-K`` per amorphous one (its path over the
    last ``trail_s`` s, a LineStrip, and ``τK``); entities live until the next message. Open it
    beside the log: times are the log's.
    """
    import foxglove

    from .mcap_io import close_foxglove
    from foxglove import Context
    from foxglove.channels import SceneUpdateChannel
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions
    from foxglove.messages import (Color, Duration, LinePrimitive, LinePrimitiveLineType, Point3, Pose, Quaternion,
                                   SceneEntity, SceneUpdate, TextPrimitive, Timestamp, Vector3)

    dest = check_destination(out, force)
    sd = SceneData(folder)
    step = int(every_s * 1e9)
    life = Duration(sec=(step + step // 2) // 1_000_000_000, nsec=(step + step // 2) % 1_000_000_000)
    ident = Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
    green, orange = Color(r=0.1, g=0.7, b=0.2, a=1.0), Color(r=0.95, g=0.5, b=0.1, a=1.0)

    def text(xy: np.ndarray, s: str, col: Any) -> Any:
        return TextPrimitive(pose=Pose(position=Vector3(x=float(xy[0]), y=float(xy[1]), z=0.9),
                                       orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                             billboard=True, font_size=14.0, scale_invariant=True, color=col, text=s)

    def line(p: np.ndarray, kind: Any, col: Any) -> Any:
        return LinePrimitive(type=kind, pose=ident, thickness=0.03, scale_invariant=False,
                             points=[Point3(x=float(a), y=float(b), z=0.4) for a, b in p], color=col)

    n = 0
    ctx = Context()
    with atomic_path(dest) as tmp:
        writer = foxglove.open_mcap(str(tmp), context=ctx,
                                    writer_options=MCAPWriteOptions(compression=MCAPCompression.Zstd,
                                                                    compression_threads=0))
        try:
            ch = SceneUpdateChannel("/opal/scene", context=ctx)
            for t in range(int(sd.scan_t[0]), int(sd.scan_t[-1]) + 1, max(1, step)):
                sc = sd.scene(t, trail_s, every_s)
                ts = Timestamp(sec=t // 1_000_000_000, nsec=t % 1_000_000_000)
                ents = [SceneEntity(timestamp=ts, frame_id="map", id=f"object-{tid}", lifetime=life,
                                    lines=[line(h, LinePrimitiveLineType.LineLoop, green)],
                                    texts=[text(h.mean(axis=0), f"class {cid}", green)])
                        for tid, cid, h in sc["classified"]]
                ents += [SceneEntity(timestamp=ts, frame_id="map", id=f"amorphous-{tid}", lifetime=life,
                                     lines=[line(p, LinePrimitiveLineType.LineStrip, orange)] if len(p) > 1 else [],
                                     texts=[text(p[-1], f"τ{tid}", orange)])
                         for tid, p, _ in sc["amorphous"]]
                ch.log(SceneUpdate(entities=ents), log_time=t)
                n += 1
        finally:
            close_foxglove(writer)
    return n
