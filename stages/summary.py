"""A short human summary of a scan table, and where ``opal demo`` draws its figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.compute as pc

from .artifacts import read_metadata
from .ingest import read_scans


def summarise(path: str | Path) -> list[str]:
    """Lines describing the scans: count, duration, beams, field of view, path, returns, labels."""
    t = read_scans(path)
    n = t.num_rows
    if n == 0:
        return [f"{path}: no scans"]
    time_ns = t["time_ns"].to_numpy()
    lengths = pc.list_value_length(t["ranges"]).to_numpy()
    ranges = np.concatenate([np.asarray(c.values) for c in t["ranges"].chunks])
    inc = t["angle_increment"].to_numpy()
    a0 = t["angle_min"].to_numpy()
    xy = np.c_[t["pose_x"].to_numpy(), t["pose_y"].to_numpy()]
    path_m = float(np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=1)))
    dur = (time_ns[-1] - time_ns[0]) / 1e9
    lines = [
        f"scans: {n} over {dur:.1f} s ({(n - 1) / dur if dur > 0 else 0:.1f} Hz)",
        f"beams: {int(lengths.min())}-{int(lengths.max())} per scan, field of view "
        f"{np.degrees(a0[0]):.1f}..{np.degrees(a0[0] + inc[0] * (lengths[0] - 1)):.1f} deg, "
        f"range max {t['range_max'][0].as_py():.1f} m",
        f"returns: {np.isfinite(ranges).mean():.1%} of beams, "
        f"median range {np.median(ranges[np.isfinite(ranges)]):.2f} m",
        f"laser path: {path_m:.1f} m",
    ]
    if t["beam_labels"].null_count < n:
        labels = np.concatenate([np.asarray(c.values) for c in t["beam_labels"].chunks])
        ent = labels[labels > 0]
        lines.append(f"beam labels: {np.mean(labels == 0):.1%} static world, {np.mean(labels > 0):.1%} on "
                     f"{len(np.unique(ent))} movable entities, {np.mean(labels < 0):.1%} no return")
        err = np.hypot(t["pose_x"].to_numpy() - t["true_pose_x"].to_numpy(),
                       t["pose_y"].to_numpy() - t["true_pose_y"].to_numpy())
        lines.append(f"localisation error: median {np.median(err) * 100:.1f} cm, max {err.max() * 100:.1f} cm")
    src = read_metadata(path).get("source", {})
    if "scenario" in src:
        lines.append(f"source: scenario {src['scenario']}, seed {src.get('seed')}, opal {src.get('opal_version')}")
    return lines


def demo_window(time_ns: np.ndarray, at_s: float = 75.0, span_s: float = 20.0) -> tuple[int, float, float]:
    """Where ``opal demo`` draws Fig. 4.1 (a scan) and Fig. 4.6 (a time window), from the scans' times
    ``time_ns`` (int64 ns, ascending): the last scan at most ``at_s`` seconds (s) after the first, and
    the ``span_s`` seconds ending there (from 0 at the first scan). A log shorter than ``at_s`` gives
    its last scan and its last ``span_s`` seconds. Returns ``(scan, from_s, to_s)``."""
    t = np.asarray(time_ns, dtype=np.int64)
    if t.size == 0:
        raise ValueError("demo_window: no scans")
    rel = (t - t[0]) / 1e9
    scan = max(int(np.searchsorted(rel, at_s, side="right")) - 1, 0)
    to_s = float(rel[scan])
    return scan, max(0.0, to_s - span_s), to_s


def demo_window_of(scans: str | Path) -> tuple[int, float, float]:
    """:func:`demo_window` of the scan table at ``scans``."""
    return demo_window(read_scans(scans, columns=["time_ns"])["time_ns"].to_numpy())
