"""Parameters of object discovery (thesis §4.2.1 individuation, §4.2.2 tracking).

One frozen dataclass shared by :mod:`stages.background`, :mod:`stages.individuate` and
:mod:`stages.track`, so one ``--params`` TOML file configures the whole discovery pipeline and the
same resolved values go into every artifact's metadata.

The thesis gives δ_I, δ_T, δ_R and the two-missing-frames rule, the 0.1 m grid resolution (§5.6)
and the rim of unlabelled cells (§4.2.1, footnote 1). Everything else (the occupancy model's
log-odds increments and clamps, the free threshold, the no-return rule, the pose-jump test, the
minimum snapshot size for a new tracker) is ours: the thesis is silent about it.

A TOML file overrides any subset of the fields at the top level::

    delta_I = 0.4          # m
    resolution = 0.05      # m
    rim = false
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .errors import ParameterError
from .params import field, from_dict, load_toml, validate


TRACK_FIELDS = ("delta_T", "delta_R", "missing_frames", "min_points", "permanence", "still_s", "still_min_s",
                "still_margin")
"""The fields of :class:`DiscoveryParams` that tracking reads (stages.track); individuation reads the
others. The tracks record these as given and the others as their snapshots record them, and
individuation's stage key leaves them out."""


@dataclass(frozen=True)
class DiscoveryParams:
    """Background model, individuation and tracking parameters (SI units, log-odds in nats)."""

    # --- individuation, §4.2.1
    # m: δ_I, close(x_i, x_j) ≡ ‖x_i − x_j‖ < δ_I (§4.2.1)
    delta_I: float = field(0.5, unit="m", symbol="δ_I", lo=1e-6, hi=100.0,
                           doc="two dynamic endpoints of one scan are close when nearer than this; "
                               "snapshots are the connected components of close (§4.2.1)")
    # --- tracking, §4.2.2
    # m: δ_T, d_S(S_t, S') < δ_T for a successor (§4.2.2)
    delta_T: float = field(1.0, unit="m", symbol="δ_T", lo=1e-6, hi=100.0,
                           doc="largest snapshot dissimilarity d_S of a successor (§4.2.2)")
    # m: δ_R, the margin that makes a successor clear (§4.2.2)
    delta_R: float = field(0.01, unit="m", symbol="δ_R", lo=0.0, hi=100.0,
                           doc="a successor is clear when every rival is farther by more than this (§4.2.2)")
    # frames: a tracker survives two missing frames, the third ends it (§4.2.2)
    missing_frames: int = field(2, unit="scans", lo=0, hi=10_000,
                                doc="consecutive scans without a successor a tracker tolerates (§4.2.2)")
    # readings: ours (the thesis says only "large" unexplained snapshots start trackers)
    min_points: int = field(3, unit="readings", lo=1, hi=100_000,
                            doc="smallest snapshot that starts a new tracker; smaller ones are noise "
                                "(ours; individuation still writes every snapshot)")
    # --- object permanence for still objects (ours: the thesis's extension, §4.2.2, §4.3.1; stages.track)
    permanence: bool = field(True, doc="a tracker that starts still where a still tracker ended continues it, "
                                       "so a still object keeps its identity while out of view "
                                       "(stages.track.link_still_trackers; ours)")
    # s: ours
    still_s: float = field(2.0, unit="s", lo=0.0, hi=1e6,
                           doc="window at a tracker's end and at its start over which its object must be still "
                               "for permanence (ours)")
    # s: ours
    still_min_s: float = field(1.0, unit="s", lo=0.0, hi=1e6,
                               doc="the window must span at least this much tracking: a shorter tracker gives "
                                   "no evidence of stillness (ours)")
    # m: ours
    still_margin: float = field(0.1, unit="m", lo=0.0, hi=100.0,
                                doc="still: every centre of the window within the tracker's largest snapshot "
                                    "radius plus this of the window's median centre (ours; discovery seeds 1-2: "
                                    "still objects within 0.11 m at a tracker's end, 0.01 m at its start, "
                                    "pedestrians beyond 0.13 m)")
    # --- the occupancy grid, §4.2.1 / §5.6
    # m: 0.1 m cells (§5.6)
    resolution: float = field(0.1, unit="m", lo=0.001, hi=10.0,
                              doc="side of an occupancy-grid cell (§5.6)")
    # probability: a cell is unoccupied while its occupancy probability is below this (ours)
    p_free: float = field(0.2, unit="", symbol="p_free", lo=1e-6, hi=0.5,
                          doc="a cell is unoccupied while its occupancy probability is below this; "
                              "once unoccupied it is transient for good (§4.2.1; the value is ours)")
    # nats: log-odds added to a cell a beam passes through (ours; ≈ logit 0.4)
    l_free: float = field(-0.4, unit="log-odds", symbol="l_free", lo=-30.0, hi=-0.001,
                          doc="log-odds increment of a cell a beam passes through (ours)")
    # nats: log-odds added to the cell a beam ends in (ours; ≈ logit 0.7)
    l_occ: float = field(0.85, unit="log-odds", symbol="l_occ", lo=0.001, hi=30.0,
                         doc="log-odds increment of the cell a beam ends in (ours)")
    # nats: lower clamp (ours)
    l_min: float = field(-2.0, unit="log-odds", symbol="l_min", lo=-30.0, hi=0.0,
                         doc="log-odds never fall below this (ours): a long-free cell becomes "
                             "occupied again after a few hits")
    # nats: upper clamp (ours)
    l_max: float = field(3.5, unit="log-odds", symbol="l_max", lo=0.0, hi=30.0,
                         doc="log-odds never rise above this (ours): how many scans seeing through a "
                             "long-occupied cell it takes to make it unoccupied")
    # the footnote of §4.2.1, on by default
    rim: bool = field(True, doc="a transient cell also needs its neighbours (those within rim_width cells; "
                                "footnote 1 of §4.2.1 has the 8 next to it) to have been unoccupied, leaving "
                                "an unlabelled rim around permanent cells")
    # cells: 1 = the 8 neighbours of the footnote; 3 (ours) = the 48 cells within 0.3 m
    rim_width: int = field(3, unit="cells", lo=1, hi=10,
                           doc="with rim: the neighbours that must have been unoccupied are those within this "
                               "many cells: 1 = the 8 neighbours of footnote 1 (§4.2.1); our default 3 "
                               "absorbs the simulated localisation error (σ = 4 cm per axis plus 0.5° of "
                               "heading moves wall readings by 10-15 cm) and walls seen at grazing angles "
                               "through doorways. Discovery seed 2: false-dynamic rate 1.28 % with 2 cells, "
                               "0.053 % with 3, the static readings labelled static unchanged (37.4 %), "
                               "beams on objects labelled dynamic unchanged (99.9 %)")
    # ours: which neighbours hold the rim
    rim_of_hits: bool = field(False, doc="with rim: only a neighbour that a reading has ended in and that has "
                                         "not yet been unoccupied withholds the transient label, not one that no "
                                         "reading ever ended in (ours; off, the default: every neighbour must have "
                                         "been unoccupied, footnote 1 of §4.2.1 read literally). Off, a cell beside "
                                         "never-observed ones (the shadow of what stands in front of the laser) is "
                                         "never transient, so a person standing at a shadow's edge reads neither "
                                         "(positive_1 scans 373-377); but for a moving robot the never-observed "
                                         "inside of a wall keeps the rim in front of it where localisation error "
                                         "has made the wall's own cells unoccupied (discovery seed 2 with it on: "
                                         "false-dynamic rate 1.1 % against 0.06 %), and on a fixed laser a thin "
                                         "static object seen in alternate scans turns dynamic (positive_1: false "
                                         "tracked snapshots per scan 0.71 -> 1.48)")
    # the thesis's semantics are online; hindsight is our named extra
    hindsight: bool = field(False, doc="label every reading with the final grid instead of the grid "
                                       "as it stood at the reading's time (ours; the thesis is online)")
    # ours: REP 117 says +inf means nothing within range_max
    free_on_no_return: bool = field(True, doc="a no-return beam (+inf) clears the cells along it up to "
                                              "the scan's range_max, at most no_return_range (ours; off: it "
                                              "changes nothing)")
    # m: ours, like gmapping's maxUrange; the thesis's SICK reads 8 m
    no_return_range: float = field(8.0, unit="m", lo=0.0, hi=1e6,
                                   doc="how far a no-return beam clears at most: a real laser also misses "
                                       "dark or shiny surfaces near by, and a nominal range_max of 80 m "
                                       "would clear through walls seen in other scans (ours)")
    # m and m/s: ours
    jump_distance: float = field(0.5, unit="m", lo=0.0, hi=1e6,
                                 doc="a pose jump: the laser moves farther than jump_distance + jump_speed · Δt "
                                     "between consecutive scans; warned about and flagged for tracking (ours)")
    jump_speed: float = field(2.0, unit="m/s", lo=0.0, hi=1e6,
                              doc="the fastest the laser really moves (see jump_distance; ours)")
    # cells: ours
    max_cells: int = field(50_000_000, unit="cells", lo=1, hi=2_000_000_000,
                           doc="refuse a grid with more cells than this (the extent is the laser path "
                               "± the longest range), about 10 bytes each")
    # scans: ours, speed only
    batch_scans: int = field(32, unit="scans", lo=1, hi=100_000,
                             doc="scans per vectorised grid update (speed and memory only: the result "
                                 "does not depend on it)")

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v, want = getattr(self, f.name), type(f.default)
            ok = isinstance(v, bool) if want is bool else (
                isinstance(v, int) and not isinstance(v, bool) if want is int else
                isinstance(v, (int, float)) and not isinstance(v, bool))
            if not ok:
                raise ParameterError(f"DiscoveryParams.{f.name} = {v!r} is not a{'n' if want is int else ''} "
                                     f"{want.__name__}")
        validate(self)
        if not self.l_min < logit(self.p_free) < 0.0:
            raise ParameterError(
                f"DiscoveryParams: l_min = {self.l_min} must lie below logit(p_free) = "
                f"{logit(self.p_free):.4f} (else no cell could ever be unoccupied)")


def logit(p: float) -> float:
    """Log-odds of a probability: ln(p / (1 − p))."""
    return math.log(p / (1.0 - p))


def load_params(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> DiscoveryParams:
    """Defaults, overridden by a TOML file (top-level keys, or the ``[discovery]`` table of a file of
    `opal run`'s tables, all checked) and then by ``overrides`` (e.g. ``{"hindsight": True}`` from a
    CLI flag)."""
    values: dict[str, Any] = {}
    source = "parameters"
    if path is not None:
        data = load_toml(path)
        source = str(path)
        tables = sorted(k for k, v in data.items() if isinstance(v, dict))
        if tables:
            # a file of `opal run`'s tables: every table and key checked as `opal run` checks them (an
            # unknown one, or a key beside the tables, is an error), its [discovery] table used
            from .pipeline import load_run_params

            load_run_params(path)
            if "discovery" not in tables:
                raise ParameterError(f"{path}: no [discovery] table (only {', '.join(f'[{t}]' for t in tables)}): "
                                     "these parameters are the discovery stages'")
            values.update(data["discovery"])
        else:
            values.update(data)
    values.update(overrides or {})
    return from_dict(DiscoveryParams, values, source=source)
