"""Figures of action learning redrawn from our artifacts (matplotlib, Agg, PNG).

:func:`threshold_figure` — the threshold ε of §6.4 for each of the five actions of Fig. 6.2: the
samples the learner thresholds (δ for inc, −δ for dec, ‖δ‖ for location) as a histogram, the Parzen
density it thresholds, our ε and the thesis's.

:func:`adequacy_figure` — Table 6.3 over seeds: for each utility and action of Fig. 6.2, on how many
seeds the action was learned and adequate, with the thesis's verdict.

Figures are drawn on a bare :class:`matplotlib.figure.Figure` (no pyplot state) and written
atomically.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .figures import new_figure, save_png
from .learn_actions import (ActionLearningParams, PerceptSequence, ThresholdChoice, examples, parzen_density,
                            parzen_threshold, threshold_samples)


@dataclass(frozen=True)
class ThresholdPanel:
    """One action's threshold: its name (``I`` .. ``V``), the samples ε was chosen on, the choice the
    learner made on them, the thesis's ε, and the unit of both."""

    name: str
    title: str
    samples: np.ndarray
    choice: ThresholdChoice
    thesis: float
    unit: str


def threshold_panels(seq: PerceptSequence, thesis: Mapping[tuple[str, str], float],
                     names: Mapping[tuple[str, str], str], params: ActionLearningParams | None = None
                     ) -> list[ThresholdPanel]:
    """The panels of :func:`threshold_figure` for one percept sequence: the samples of each action in
    ``names`` ((filter, ``inc`` / ``dec`` / ``dir``) → name) exactly as :func:`learn_action` takes them
    (its examples, with ``params``' lag), and :func:`parzen_threshold`'s choice on them."""
    p = params or ActionLearningParams()
    out = []
    for (f, b), name in names.items():
        x = threshold_samples(examples(seq, f, p.motor_lag, p.lost_as_negative).delta, b)
        if x.size < 2:
            continue
        what = {"inc": "δ", "dec": "−δ", "dir": "‖δ‖"}[b]
        unit = "°" if f == "angle" else "m"
        out.append(ThresholdPanel(name, f"{name}: {f} {b if b != 'dir' else '‖δ‖'} ({what}, {unit})", x,
                                  parzen_threshold(x, p), float(thesis[(f, b)]), unit))
    return out


def threshold_figure(path: str | Path, panels: Sequence[ThresholdPanel], title: str,
                     params: ActionLearningParams | None = None) -> Path:
    """One panel per action: the histogram of its samples, the Parzen density (the kernel width the
    learner used), our ε (solid, with the rule that set it) and the thesis's (dashed). The x axis is
    cut at the 0.5 and 99.5 percentiles (and always shows zero and both thresholds)."""
    p = params or ActionLearningParams()
    n = max(1, len(panels))
    fig = new_figure(3.1 * n, 3.0)
    for k, pn in enumerate(panels):
        ax = fig.add_subplot(1, n, k + 1)
        lo, hi = np.percentile(pn.samples, [0.5, 99.5])
        lo = min(float(lo), 0.0)
        hi = max(float(hi), pn.choice.epsilon, pn.thesis) * 1.1
        inside = pn.samples[(pn.samples >= lo) & (pn.samples <= hi)]
        ax.hist(inside, bins=40, range=(lo, hi), density=True, color="0.8", label=f"samples ({pn.samples.size})")
        if pn.choice.bandwidth > 0:
            grid, dens = parzen_density(pn.samples, pn.choice.bandwidth, p.parzen_grid_step * pn.choice.bandwidth)
            sel = (grid >= lo) & (grid <= hi)
            # the density over all samples, scaled to the histogram's share of them
            ax.plot(grid[sel], dens[sel] * pn.samples.size / max(1, inside.size), "-", color="C0", lw=1.2,
                    label=f"Parzen, h = {pn.choice.bandwidth:.3g} {pn.unit}")
        fmt = "{:.1f}" if pn.unit == "°" else "{:.3f}"
        ax.axvline(pn.choice.epsilon, color="C3", lw=1.2,
                   label=f"ε ours = {fmt.format(pn.choice.epsilon)} ({pn.choice.rule})")
        ax.axvline(pn.thesis, color="k", lw=1.0, ls="--", label=f"ε thesis = {fmt.format(pn.thesis)}")
        ax.set_xlim(lo, hi)
        ax.set_title(pn.title, fontsize=8)
        ax.set_xlabel(pn.unit, fontsize=7)
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=5.5, loc="upper right")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return save_png(fig, Path(path))


def adequacy_figure(path: str | Path, counts: Mapping[str, Sequence[int]], seeds: int, actions: Sequence[str],
                    thesis: Mapping[str, str], title: str) -> Path:
    """A grid, utilities × actions: the number of seeds (of ``seeds``) on which the action was learned and
    adequate (``counts[utility][i]``), shaded by it, with the thesis's Table 6.3 verdict (``thesis[utility]``,
    one Y/N per action) in brackets; the row's mean adequate actions per seed at its right."""
    us = list(counts)
    m = np.array([counts[u] for u in us], dtype=float).reshape(len(us), len(actions))
    fig = new_figure(1.1 * len(actions) + 2.6, 0.45 * len(us) + 1.2)
    ax = fig.add_subplot(1, 1, 1)
    ax.imshow(m, cmap="Greens", vmin=0, vmax=max(1, seeds), aspect="auto")
    for i, u in enumerate(us):
        for j in range(len(actions)):
            t = thesis.get(u, "")
            ax.text(j, i, f"{int(m[i, j])}/{seeds}" + (f" ({t[j]})" if j < len(t) else ""), ha="center",
                    va="center", fontsize=7, color="white" if m[i, j] > 0.6 * seeds else "black")
        ax.text(len(actions) - 0.4, i, f"mean {m[i].sum() / max(1, seeds):.1f}", ha="left", va="center", fontsize=7)
    ax.set_xticks(range(len(actions)), list(actions), fontsize=7)
    ax.set_yticks(range(len(us)), us, fontsize=7)
    ax.set_xlim(-0.5, len(actions) + 0.3)
    ax.set_title(title, fontsize=8)
    fig.tight_layout()
    return save_png(fig, Path(path))
