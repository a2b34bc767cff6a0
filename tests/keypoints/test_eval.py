from __future__ import annotations

import numpy as np
import pytest

from keypoints.eval import correct, format_report, pck, pck_curve, pck_report, plot_curve


def _case():
    truth = np.zeros((2, 12, 2))
    pred = truth.copy()
    pred[0, :, 0] = np.arange(12)  # errors 0..11 px on vehicle 0
    pred[1, :, 1] = 20.0  # vehicle 1 all 20 px off
    vis = np.full((2, 12), 2)
    vis[0, 6:] = 1  # vehicle 0: 6 occluded
    side = np.array([50.0, 100.0])
    return pred, truth, vis, side


def test_pck_known_answer():
    pred, truth, vis, side = _case()
    # alpha 0.1: vehicle 0 threshold 5 px -> errors 0..5 correct (6 of 12)
    c = correct(pred, truth, side, 0.1)
    assert c[0].sum() == 6 and c[1].sum() == 0
    assert pck(pred, truth, side, vis == 2, 0.1) == pytest.approx(6 / 18)
    assert pck(pred, truth, side, vis == 1, 0.1) == pytest.approx(0.0)
    assert pck(pred, truth, side, vis == 1, 0.18) == pytest.approx(4 / 6)  # 9 px: 6..9
    assert np.isnan(pck(pred, truth, side, np.zeros_like(vis, bool), 0.1))


def test_report_bins_by_not_visible_count():
    pred, truth, vis, side = _case()
    rep = pck_report(pred, truth, vis, side)
    assert rep["n_visible"] == 18 and rep["n_occluded"] == 6
    bins = {b["invisible"]: b for b in rep["by_invisible"]}
    assert bins["0-4"]["vehicles"] == 1 and bins["6-6"]["vehicles"] == 1
    assert bins["5-5"]["vehicles"] == 0 and np.isnan(bins["5-5"]["pck"]["0.1"])
    assert bins["6-6"]["pck"]["0.1"] == pytest.approx(0.5)
    assert bins["0-4"]["pck"]["0.15"] == pytest.approx(0.0)  # 15 px < 20 px
    assert "visible" in format_report(rep)


def test_curve_is_monotone_and_plots(tmp_path):
    pred, truth, vis, side = _case()
    curves = pck_curve(pred, truth, vis, side)
    assert np.all(np.diff(curves["all"]) >= 0)
    assert curves["all"][0] == pytest.approx(1 / 24)  # only the exact hit at alpha 0
    out = plot_curve(curves, tmp_path / "c.png")
    assert out.stat().st_size > 1000


def test_shape_mismatch_is_an_error():
    with pytest.raises(ValueError, match="12, 2"):
        correct(np.zeros((2, 11, 2)), np.zeros((2, 11, 2)), np.ones(2), 0.1)
