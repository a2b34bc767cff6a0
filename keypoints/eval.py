"""PCK evaluation (numpy only): the seed report's metric and its Figure 5-9 view.

A predicted keypoint is correct when it lies within ``alpha * L`` of the truth, L = the
longer side of the vehicle's tight box (same pixel units as the keypoints). Keypoints are
scored per visibility class (visible / occluded) and per vehicle grouped by how many of
its 12 keypoints are not visible.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from keypoints.errors import LabelError
from keypoints.schema import NUM_KEYPOINTS, VIS_OCCLUDED, VIS_VISIBLE

log = logging.getLogger(__name__)

ALPHAS: tuple[float, ...] = (0.05, 0.1, 0.15)
#: Bins of "number of keypoints not visible" per vehicle, inclusive ranges.
INVISIBLE_BINS: tuple[tuple[int, int], ...] = ((0, 4), (5, 5), (6, 6), (7, 8), (9, 12))
# (a rigid box-like vehicle hides at least 4 of its 12 keypoints from any viewpoint, so
# the bins are finest where the vehicles are)


def correct(pred: np.ndarray, truth: np.ndarray, box_side: np.ndarray, alpha: float) -> np.ndarray:
    """(N, 12) bool: ||pred - truth|| <= alpha * L; pred, truth (N, 12, 2) px; L (N,) px."""
    pred = np.asarray(pred, np.float64)
    truth = np.asarray(truth, np.float64)
    side = np.asarray(box_side, np.float64).reshape(-1, 1)
    if pred.shape != truth.shape or pred.shape[1:] != (NUM_KEYPOINTS, 2):
        raise LabelError(f"pred {pred.shape} and truth {truth.shape} must both be (N, 12, 2)")
    if side.shape[0] != pred.shape[0]:
        raise LabelError(f"box_side has {side.shape[0]} rows for {pred.shape[0]} vehicles")
    return np.linalg.norm(pred - truth, axis=-1) <= alpha * side


def pck(
    pred: np.ndarray, truth: np.ndarray, box_side: np.ndarray, mask: np.ndarray, alpha: float
) -> float:
    """Fraction of the keypoints selected by ``mask`` (N, 12) that are correct; NaN if none."""
    m = np.asarray(mask, bool)
    if not m.any():
        return float("nan")
    return float(correct(pred, truth, box_side, alpha)[m].mean())


def pck_report(
    pred: np.ndarray,
    truth: np.ndarray,
    visibility: np.ndarray,
    box_side: np.ndarray,
    alphas: Sequence[float] = ALPHAS,
) -> dict:
    """PCK per alpha for visible, occluded and all in-crop keypoints, and per bin of the
    number of not-visible keypoints per vehicle (seed Figure 5-9).

    Returns {"visible": {alpha: pck}, "occluded": {...}, "all": {...},
    "by_invisible": [{"invisible": "a-b", "vehicles": n, "pck": {alpha: pck}}], counts}.
    """
    vis = np.asarray(visibility)
    visible = vis == VIS_VISIBLE
    occluded = vis == VIS_OCCLUDED
    labelled = visible | occluded
    out: dict = {
        "n_vehicles": int(vis.shape[0]),
        "n_visible": int(visible.sum()),
        "n_occluded": int(occluded.sum()),
    }
    for name, m in (("visible", visible), ("occluded", occluded), ("all", labelled)):
        out[name] = {f"{a:g}": pck(pred, truth, box_side, m, a) for a in alphas}
    n_invisible = NUM_KEYPOINTS - visible.sum(axis=1)
    bins = []
    for lo, hi in INVISIBLE_BINS:
        rows = (n_invisible >= lo) & (n_invisible <= hi)
        m = labelled & rows[:, None]
        bins.append(
            {
                "invisible": f"{lo}-{hi}",
                "vehicles": int(rows.sum()),
                "pck": {f"{a:g}": pck(pred, truth, box_side, m, a) for a in alphas},
            }
        )
    out["by_invisible"] = bins
    return out


def pck_curve(
    pred: np.ndarray,
    truth: np.ndarray,
    visibility: np.ndarray,
    box_side: np.ndarray,
    alphas: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """PCK against alpha (default 0..0.3) for each invisible-count bin plus all keypoints."""
    a = np.linspace(0.0, 0.3, 31) if alphas is None else np.asarray(alphas)
    vis = np.asarray(visibility)
    labelled = vis >= VIS_OCCLUDED
    n_invisible = NUM_KEYPOINTS - (vis == VIS_VISIBLE).sum(axis=1)
    curves = {"alpha": a}
    curves["all"] = np.array([pck(pred, truth, box_side, labelled, x) for x in a])
    for lo, hi in INVISIBLE_BINS:
        m = labelled & ((n_invisible >= lo) & (n_invisible <= hi))[:, None]
        curves[f"{lo}-{hi} invisible"] = np.array([pck(pred, truth, box_side, m, x) for x in a])
    return curves


def plot_curve(curves: dict[str, np.ndarray], path: str | Path, title: str = "") -> Path:
    """Write the PCK-vs-alpha curves (seed Figure 5-9 style) to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4.0), dpi=110)
    for name, ys in curves.items():
        if name == "alpha" or np.all(np.isnan(ys)):
            continue
        ax.plot(curves["alpha"], ys, label=name, lw=2 if name == "all" else 1.2)
    ax.set_xlabel("alpha (fraction of the longer box side)")
    ax.set_ylabel("PCK")
    ax.set_ylim(0, 1.01)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title(title or "PCK vs alpha by number of not-visible keypoints")
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out)
    plt.close(fig)
    return out


def format_report(report: dict) -> str:
    """Human table of :func:`pck_report` output."""
    alphas = list(report["visible"].keys())
    head = f"{'keypoints':>16} " + " ".join(f"PCK@{a:>5}" for a in alphas)
    lines = [head, "-" * len(head)]
    for name in ("visible", "occluded", "all"):
        lines.append(f"{name:>16} " + " ".join(f"{report[name][a]:9.3f}" for a in alphas))
    lines.append("")
    lines.append(f"{'not visible':>11} {'vehicles':>8} " + " ".join(f"PCK@{a:>5}" for a in alphas))
    for b in report["by_invisible"]:
        vals = " ".join(f"{b['pck'][a]:9.3f}" for a in alphas)
        lines.append(f"{b['invisible']:>11} {b['vehicles']:>8} {vals}")
    return "\n".join(lines)


def evaluate(predictor, crops, batch: int = 256) -> dict:
    """Score a :class:`keypoints.infer.KeypointPredictor` on labelled crops.

    Every crop is framed with the run-time convention (no augmentation). Returns
    {"graph": pck_report of the final keypoints, "hourglass": pck_report of the hourglass'
    own soft-argmax, "class_accuracy", "visibility_accuracy", "curve": pck_curve arrays}.
    """
    from keypoints.data import stack_examples

    crops = list(crops)
    if not crops:
        raise LabelError("no crops to evaluate")
    outs, exs = [], []
    for i in range(0, len(crops), batch):
        ex = stack_examples(crops[i : i + batch], predictor.input_size)
        outs.append(predictor.run_crops(ex["image"]))
        exs.append(ex)
    raw = {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}
    ex = {k: np.concatenate([e[k] for e in exs]) for k in exs[0] if k != "image"}
    args = (ex["keypoints"], ex["visibility"], ex["box_side"])
    return {
        "graph": pck_report(raw["xy"], *args),
        "hourglass": pck_report(raw["xy_hourglass"], *args),
        "class_accuracy": float((raw["class_prob"].argmax(1) == ex["class_id"]).mean()),
        "visibility_accuracy": float((raw["vis_prob"].argmax(-1) == ex["visibility"]).mean()),
        "curve": pck_curve(raw["xy"], *args),
    }
