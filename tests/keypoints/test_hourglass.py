from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from keypoints.hourglass import HourglassConfig, KeypointHourglass, soft_argmax  # noqa: E402


@pytest.mark.parametrize(
    "cfg",
    [HourglassConfig(), HourglassConfig(input_size=96, stacks=2, channels=32, order=2)],
)
def test_output_shapes(cfg):
    model = KeypointHourglass(cfg).eval()
    s = cfg.input_size
    with torch.no_grad():
        out = model(torch.rand(3, 3, s, s) * 255)
    hs = cfg.heatmap_size
    assert len(out["heatmaps"]) == cfg.stacks
    assert out["heatmaps"][-1].shape == (3, 12, hs, hs)
    assert out["xy"].shape == (3, 12, 2)
    assert out["conf"].shape == (3, 12)
    assert out["class_logits"].shape == (3, 6)
    assert float(out["conf"].min()) >= 0.0 and float(out["conf"].max()) <= 1.0


def test_soft_argmax_of_a_sharp_peak_is_the_cell_centre_in_input_pixels():
    heat = torch.zeros(1, 12, 16, 16)
    heat[0, 0, 5, 10] = 1.0  # row 5, column 10
    xy = soft_argmax(heat, beta=200.0, stride=4)
    # cell 10 covers input px 40..43 -> centre 41.5; cell 5 -> 21.5
    assert xy[0, 0, 0].item() == pytest.approx(41.5, abs=1e-3)
    assert xy[0, 0, 1].item() == pytest.approx(21.5, abs=1e-3)
    # a flat map decodes to the crop centre
    assert xy[0, 1, 0].item() == pytest.approx(31.5, abs=1e-4)


def test_soft_argmax_interpolates_between_cells():
    heat = torch.zeros(1, 12, 16, 16)
    heat[0, 0, 8, 3] = heat[0, 0, 8, 4] = 1.0  # equal peaks -> halfway
    xy = soft_argmax(heat, beta=200.0, stride=4)
    assert xy[0, 0, 0].item() == pytest.approx((13.5 + 17.5) / 2, abs=1e-3)


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="divisible"):
        KeypointHourglass(HourglassConfig(input_size=64, order=5))
    with pytest.raises(ValueError, match="stem_stride"):
        KeypointHourglass(HourglassConfig(input_size=48, stem_stride=3))
