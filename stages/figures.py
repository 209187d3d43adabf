"""Figures of the thesis redrawn from our artifacts (matplotlib, Agg, PNG).

:func:`fig_4_1` — Fig. 4.1, object individuation: (a) the occupancy grid up to time t with the
region shown in (b) and (c) boxed; (b) the readings of the scan at t, static (+) or dynamic (□)
by the grid cells they fall in, the robot (▷); (c) the dynamic readings clustered into snapshots,
each circled (centre of mass, radius).

Figures are drawn on a bare :class:`matplotlib.figure.Figure` (no pyplot state) and written
atomically.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from .artifacts import artifact_file, atomic_path, check_destination, parquet_file, read_parquet
from .background import (DYNAMIC, NEITHER, NEVER, NO_RETURN, PERMANENT, RIM, STATIC, TRANSIENT, UNKNOWN,
                         cell_labels, scan_batch, transient_since)
from .errors import InputError
from .ingest import SCAN_SCHEMA

_GRID_RGB = {UNKNOWN: (0.80, 0.80, 0.80), PERMANENT: (0.10, 0.10, 0.10), TRANSIENT: (1.0, 1.0, 1.0),
             RIM: (0.55, 0.55, 0.55)}


def new_figure(w: float, h: float, layout: str | None = None) -> Any:
    """A bare matplotlib figure of ``w`` × ``h`` inches on an Agg canvas (no pyplot state);
    ``layout``: matplotlib's layout engine (``"constrained"``, ...), none by default."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), layout=layout)
    FigureCanvasAgg(fig)
    return fig


def save_png(fig: Any, out: Path, dpi: int = 110) -> Path:
    """Write ``fig`` to ``out`` as a PNG at ``dpi``, atomically."""
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return out


def check_scan_index(path: str | Path, index: int) -> pq.ParquetFile:
    """The scan table at ``path`` (its declared columns checked, nothing read) if it has row
    ``index``, else :class:`InputError`: cheap, so a command can check a figure's scan before its work."""
    from .artifacts import read_table

    read_table(path, SCAN_SCHEMA, "scan", columns=[])
    pf = parquet_file(path)
    n = pf.metadata.num_rows
    if not 0 <= index < n:
        raise InputError(f"{path}: no scan {index} (the table has {n} scans: 0 .. {n - 1})")
    return pf


def _scan_row(path: Path, index: int) -> dict[str, Any]:
    """One row of a scan table, reading only the row group that holds it."""
    pf = check_scan_index(path, index)
    start = 0
    for g in range(pf.metadata.num_row_groups):
        rows = pf.metadata.row_group(g).num_rows
        if index < start + rows:
            t = pf.read_row_group(g, columns=["time_ns", "pose_x", "pose_y", "pose_theta", "angle_min",
                                              "angle_increment", "range_max", "ranges"])
            return t.slice(index - start, 1).to_pylist()[0]
        start += rows
    raise InputError(f"{path}: no scan {index}")  # pragma: no cover


def grid_before(g: Any, before: int, transient: np.ndarray | None = None) -> np.ndarray:
    """The cell labels of a read ``grid.parquet`` (:func:`stages.individuate.read_grid`) as the grid
    stood before scan ``before``, with the rim rule its parameters name. A cell counts as known
    then if it was already unoccupied or hit: one the robot first saw later is unknown (its
    ``free_since`` lies beyond ``before``, which would otherwise read as permanent)."""
    params = g.metadata.get("params", {})
    rim, width = bool(params.get("rim", True)), int(params.get("rim_width", 1))
    known = g.labels != UNKNOWN
    if g.hit_since is not None:
        known = known & ((g.free_since < before) | (g.hit_since < before))
    of_hits = g.hit_since if rim and params.get("rim_of_hits", False) else None
    return cell_labels(g.free_since, known, rim, width, before, transient, hit_since=of_hits)


def figure_readings(row: dict[str, Any], scan_index: int, g: Any, tt: np.ndarray, before: int,
                    labels_file: Path | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fig. 4.1's readings of scan ``scan_index`` (``row`` of the scan table): their map x, y (m) and labels as
    the individuation gave them, from ``labels_file`` (its ``labels.parquet``) when it holds the scan,
    else from the grid ``g`` (``tt`` its transient-since) as it stood before scan ``before`` (exact for
    an online run; NEVER for the final grid)."""
    spec, fs = g.spec, g.free_since
    scan_index = int(scan_index)
    r = np.asarray(row["ranges"], dtype=np.float64)
    b = scan_batch(scan_index, np.array([row["time_ns"]]), np.array([row["pose_x"]]), np.array([row["pose_y"]]),
                   np.array([row["pose_theta"]]), np.array([row["angle_min"]]), np.array([row["angle_increment"]]),
                   np.array([row["range_max"]]), r, np.array([0, len(r)]))
    h = b.hit
    u, v = spec.grid_coords(b.x[h], b.y[h])
    iu, iv = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    inside = (iu >= 0) & (iu < spec.cols) & (iv >= 0) & (iv < spec.rows)
    lab = np.full(int(h.sum()), NEITHER, dtype=np.int8)
    c_f = fs[iv[inside], iu[inside]]
    c_t = tt[iv[inside], iu[inside]]
    lab[inside] = np.where(c_f >= before, STATIC, np.where(c_t < before, DYNAMIC, NEITHER))
    if labels_file is not None and labels_file.exists():    # what the run wrote (hindsight, rim_of_hits and all)
        got = read_parquet(labels_file, columns=["scan_index", "labels"], filters=[("scan_index", "=", scan_index)])
        if got.num_rows == 1:
            beams = np.asarray(got["labels"][0].as_py(), dtype=np.int8)
            if beams.size == h.size and not np.any(beams[h] == NO_RETURN):
                lab = beams[h]
    return b.x[h], b.y[h], lab


def fig_4_1(scans: str | Path, grid: str | Path, snapshots: str | Path, scan_index: int, path: str | Path, *,
            force: bool = True, window: float | None = None) -> Path:
    """Draw Fig. 4.1 for scan ``scan_index`` of a discovery run and write it to ``path`` (PNG).

    ``scans``: the scan table; ``grid``, ``snapshots``: the individuation's ``grid.parquet`` and
    ``snapshots.parquet``. The readings are labelled as the individuation labelled them: its
    ``labels.parquet`` beside the snapshots (else, online, from the grid's ``free_since``, which is
    exact for an online run); panel (a) shows the grid as it stood before that scan
    (:func:`grid_before`), or the final grid when the run labelled in hindsight. ``window`` (m):
    half-width of the zoomed region around the robot (default: the scan's returns' extent).
    """
    import matplotlib
    from matplotlib.patches import Circle, Rectangle

    from .individuate import read_grid, read_snapshots

    out = check_destination(path, force)
    row = _scan_row(Path(scans), int(scan_index))
    g = read_grid(grid)
    params = g.metadata.get("params", {})
    rim, width = bool(params.get("rim", True)), int(params.get("rim_width", 1))
    snaps = read_snapshots(snapshots)
    sel = np.flatnonzero(snaps["scan_index"].to_numpy() == scan_index)
    spec = g.spec
    fs = g.free_since
    tt = transient_since(fs, rim, width)
    hindsight = bool(params.get("hindsight", False))
    before = NEVER if hindsight else int(scan_index)
    lab_grid = grid_before(g, before, tt)
    xs, ys, lab = figure_readings(row, scan_index, g, tt, before, Path(snapshots).with_name(artifact_file("labels")))
    px, py, th = row["pose_x"], row["pose_y"], row["pose_theta"]
    if window is not None:
        box = (px - window, px + window, py - window, py + window)
    elif len(xs):
        pad = 0.5
        box = (min(xs.min(), px) - pad, max(xs.max(), px) + pad, min(ys.min(), py) - pad, max(ys.max(), py) + pad)
    else:
        box = (px - 2, px + 2, py - 2, py + 2)
    extent = (spec.origin_x, spec.origin_x + spec.cols * spec.resolution,
              spec.origin_y, spec.origin_y + spec.rows * spec.resolution)
    rgb = np.zeros(lab_grid.shape + (3,))
    for k, col in _GRID_RGB.items():
        rgb[lab_grid == k] = col
    fig = new_figure(15, 5.2, layout="constrained")
    ax = fig.subplots(1, 3)
    t_s = row["time_ns"] / 1e9
    # (a) the grid, cut to its known part
    ax[0].imshow(rgb, origin="lower", extent=extent, interpolation="nearest")
    rows, cols = np.nonzero(lab_grid != UNKNOWN)
    if len(rows):
        r0, ox, oy = spec.resolution, spec.origin_x, spec.origin_y
        ax[0].set_xlim(min(ox + (cols.min() - 5) * r0, box[0]), max(ox + (cols.max() + 6) * r0, box[1]))
        ax[0].set_ylim(min(oy + (rows.min() - 5) * r0, box[2]), max(oy + (rows.max() + 6) * r0, box[3]))
    ax[0].add_patch(Rectangle((box[0], box[2]), box[1] - box[0], box[3] - box[2], fill=False, ec="tab:red", lw=1.5))
    ax[0].set_title(("(a) final occupancy grid (hindsight labelling)" if hindsight
                     else f"(a) occupancy grid before scan {scan_index}")
                    + "\nblack permanent, white transient, grey rim, light unknown", fontsize=9)
    # (b) static vs dynamic readings
    faint = rgb * 0.25 + 0.75
    ax[1].imshow(faint, origin="lower", extent=extent, interpolation="nearest")
    st, dy, ne = lab == STATIC, lab == DYNAMIC, lab == NEITHER
    ax[1].plot(xs[st], ys[st], "+", color="tab:blue", ms=5, label=f"static ({st.sum()})")
    ax[1].plot(xs[dy], ys[dy], "s", mfc="none", color="tab:red", ms=5, label=f"dynamic ({dy.sum()})")
    ax[1].plot(xs[ne], ys[ne], ".", color="0.5", ms=3, label=f"neither ({ne.sum()})")
    robot = dict(marker=(3, 0, np.degrees(th) - 90), ms=12, color="tab:green", ls="none")
    ax[1].plot([px], [py], label="robot", **robot)
    ax[1].set_title(f"(b) readings of scan {scan_index} (t = {t_s:.2f} s)", fontsize=9)
    ax[1].legend(loc="upper right", fontsize=7)
    # (c) snapshots
    ax[2].imshow(faint, origin="lower", extent=extent, interpolation="nearest")
    ax[2].plot([px], [py], **robot)
    cmap = matplotlib.colormaps["tab10"]
    for k, i in enumerate(sel):
        sx = np.asarray(snaps["xs"][int(i)].as_py())
        sy = np.asarray(snaps["ys"][int(i)].as_py())
        col = cmap(k % 10)
        cx, cy, rad = (snaps[c][int(i)].as_py() for c in ("center_x", "center_y", "radius"))
        ax[2].plot(sx, sy, "s", mfc="none", color=col, ms=5)
        ax[2].add_patch(Circle((cx, cy), max(rad, 0.05), fill=False, ec=col, lw=1.2))
        ax[2].annotate(str(snaps["snapshot_id"][int(i)].as_py()), (cx, cy + rad), color=col, fontsize=7,
                       ha="center", va="bottom")
    ax[2].set_title(f"(c) {len(sel)} snapshots (δ_I = {params.get('delta_I', 0.5)} m)", fontsize=9)
    for a in ax[1:]:
        a.set_xlim(box[0], box[1])
        a.set_ylim(box[2], box[3])
    for a in ax:
        a.set_aspect("equal")
        a.set_xlabel("x (m)")
        a.set_ylabel("y (m)")
    fig.suptitle("Object individuation (thesis Fig. 4.1)", fontsize=11)
    save_png(fig, out)
    return out


def identity_timeline(path: str | Path, t_s: np.ndarray, visible: np.ndarray, entities: list[int],
                      labels: dict[int, str], tr_scan: np.ndarray, tr_ident: np.ndarray, tr_id: np.ndarray,
                      title: str = "Who tracked whom", *, force: bool = True) -> dict[str, int]:
    """Ground truth against the trackers over a whole simulated log: one row per entity (object or
    pedestrian), a mark at every scan where it is visible, in grey where no tracker's snapshot is
    mostly its readings, else in the colour of that tracker (the smallest id, if several). A change of
    colour along a row is an identity switch, grey inside a row a miss. Returns counts of what was
    drawn: the entities and the trackers that covered one."""
    import matplotlib

    out = check_destination(path, force)
    n = max(1, len(entities))
    fig = new_figure(10, 0.32 * n + 1.3)
    ax = fig.add_subplot(1, 1, 1)
    cover = np.full(visible.shape, -1, dtype=np.int64)          # (scans, entities + 1): the covering tracker
    ok = tr_ident >= 1
    order = np.argsort(tr_id[ok], kind="stable")[::-1]       # the smallest tracker id written last: it wins
    cover[tr_scan[ok][order], tr_ident[ok][order]] = tr_id[ok][order]
    used: set[int] = set()
    # trackers coloured in the order they first cover an entity, over tab10 without its grey (grey = a miss)
    palette = [c for i, c in enumerate(matplotlib.colormaps["tab10"].colors) if i != 7]
    first: dict[int, int] = {}
    for _sc, tid in sorted(zip(tr_scan[ok].tolist(), tr_id[ok].tolist())):
        first.setdefault(int(tid), len(first))

    def cmap(tid: int) -> Any:
        return palette[first[tid] % len(palette)]

    for row, e in enumerate(entities):
        vis = np.flatnonzero(visible[:, e])
        k = cover[vis, e]
        miss = vis[k < 0]
        ax.plot(t_s[miss], np.full(miss.size, row), "|", color="0.75", ms=6, mew=0.8)
        for tid in np.unique(k[k >= 0]):
            at = vis[k == tid]
            used.add(int(tid))
            ax.plot(t_s[at], np.full(at.size, row), "|", color=cmap(int(tid)), ms=8, mew=1.0)
        # the tracker's id wherever the row's tracker changes (misses between do not count)
        kk, vv = k[k >= 0], vis[k >= 0]
        for i in np.flatnonzero(np.r_[True, kk[1:] != kk[:-1]] if kk.size else []):
            ax.annotate(str(int(kk[i])), (float(t_s[vv[i]]), row + 0.3), fontsize=5, color=cmap(int(kk[i])))
    ax.set_yticks(range(len(entities)), [labels.get(e, str(e)) for e in entities], fontsize=6)
    ax.set_ylim(-0.7, n - 0.3)
    ax.invert_yaxis()
    ax.set_xlabel("time (s)")
    ax.set_title(title, fontsize=9)
    ax.tick_params(axis="x", labelsize=7)
    fig.tight_layout()
    save_png(fig, out)
    return {"entities": len(entities), "trackers": len(used)}


def busiest_figures(folder: str | Path, fig_4_1_path: str | Path, fig_4_6_path: str | Path,
                    window_s: float = 10.0) -> dict[str, Any]:
    """Fig. 4.1 at the scan of a folder's artifacts with the most tracked readings, and Fig. 4.6 over
    the ``window_s`` seconds holding the most tracked snapshots (:func:`stages.track.busiest_moment`;
    not drawn when no snapshot is tracked). Returns what they show: ``fig_4_1_scan``,
    ``fig_4_6_from_s``, ``fig_4_6_to_s`` and, when drawn, ``fig_4_6_trackers``."""
    from .track import busiest_moment, plot_tracks

    d = Path(folder)
    scan, a, b, t0 = busiest_moment(d, window_s)
    fig_4_1(d / artifact_file("scans"), d / artifact_file("grid"), d / artifact_file("snapshots"), scan,
            fig_4_1_path, force=True)
    out: dict[str, Any] = {"fig_4_1_scan": scan, "fig_4_6_from_s": a, "fig_4_6_to_s": b}
    if parquet_file(d / artifact_file("tracks")).metadata.num_rows:
        out["fig_4_6_trackers"] = plot_tracks(d, fig_4_6_path, a, b, t0_ns=t0, force=True)["trackers"]
    return out
