"""ONNX export of hourglass + soft-argmax decoding + graph network as one graph (torch).

The exported graph takes ``image`` (N, 3, S, S) float32 BGR in 0..255 and returns

- ``xy`` (N, 12, 2) crop px, the graph network's keypoints (final answer);
- ``xy_hourglass`` (N, 12, 2) crop px, the hourglass' soft-argmax alone (for evaluation);
- ``conf`` (N, 12) heat-map peak in 0..1;
- ``vis_prob`` (N, 12, 3) probabilities of (outside, occluded, visible);
- ``class_prob`` (N, 6) over VEHICLE_CLASSES.

Metadata properties carry what run time needs to frame crops and name outputs
(input size, crop margin, class and keypoint names, format version).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import onnx
import torch
from torch import nn

from keypoints.crop import DEFAULT_MARGIN
from keypoints.gnn import KeypointGraph, denormalise_xy, normalise_xy
from keypoints.hourglass import KeypointHourglass, soft_argmax
from keypoints.infer import FORMAT_VERSION, OUTPUT_NAMES
from keypoints.schema import KEYPOINT_NAMES, VEHICLE_CLASSES, flip_permutation

log = logging.getLogger(__name__)


class KeypointModel(nn.Module):
    """Hourglass and graph network chained; outputs as listed in the module docstring.

    ``flip_test``: also run the hourglass on the mirrored crop, mirror its heat maps back
    (left/right keypoints swapped) and average them, and the class logits, before decoding
    — horizontal-flip test-time augmentation, one more hourglass pass per vehicle.
    """

    def __init__(self, hourglass: KeypointHourglass, graph: KeypointGraph,
                 flip_test: bool = False):
        super().__init__()
        self.hourglass = hourglass
        self.graph = graph
        self.size = hourglass.config.input_size
        self.flip_test = bool(flip_test)
        self.register_buffer("perm", torch.tensor(flip_permutation(), dtype=torch.long),
                             persistent=False)

    def _hourglass(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        o = self.hourglass(image)
        if not self.flip_test:
            return o["xy"], o["conf"], o["class_logits"]
        f = self.hourglass(torch.flip(image, dims=[3]))
        # Mirrored cell j is cell W-1-j: flipping the map back aligns the grids exactly.
        heat = 0.5 * (o["heatmaps"][-1] + torch.flip(f["heatmaps"][-1], dims=[3])[:, self.perm])
        cfg = self.hourglass.config
        xy = soft_argmax(heat, cfg.beta, cfg.stem_stride)
        conf = heat.amax(dim=(2, 3)).clamp(0.0, 1.0)
        return xy, conf, 0.5 * (o["class_logits"] + f["class_logits"])

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        hxy, conf, logits = self._hourglass(image)
        class_prob = torch.softmax(logits, dim=-1)
        g = self.graph(normalise_xy(hxy, self.size), conf, class_prob)
        xy = denormalise_xy(g["xy_norm"], self.size)
        vis_prob = torch.softmax(g["vis_logits"], dim=-1)
        return xy, hxy, conf, vis_prob, class_prob


def export_onnx(
    hourglass: KeypointHourglass,
    graph: KeypointGraph,
    path: str | Path,
    margin: float = DEFAULT_MARGIN,
    extra_metadata: dict[str, str] | None = None,
    flip_test: bool = False,
) -> Path:
    """Write the chained model to ``path`` (opset 17, dynamic batch); returns the path.

    ``flip_test`` builds horizontal-flip test-time augmentation into the graph
    (:class:`KeypointModel`)."""
    model = KeypointModel(hourglass.eval(), graph.eval(), flip_test).eval()
    size = model.size
    dummy = torch.rand(2, 3, size, size) * 255
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(
        model,
        (dummy,),
        str(out),
        input_names=["image"],
        output_names=list(OUTPUT_NAMES),
        dynamic_axes={"image": {0: "n"}, **{k: {0: "n"} for k in OUTPUT_NAMES}},
        opset_version=17,
        dynamo=False,
    )
    proto = onnx.load(str(out))
    meta = {
        "format": FORMAT_VERSION,
        "input_size": str(size),
        "margin": repr(float(margin)),
        "classes": json.dumps(list(VEHICLE_CLASSES)),
        "keypoints": json.dumps(list(KEYPOINT_NAMES)),
        "flip_test": str(bool(flip_test)).lower(),
        **(extra_metadata or {}),
    }
    for k, v in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.checker.check_model(proto)
    onnx.save(proto, str(out))
    log.info("wrote %s (%.2f MB)", out, out.stat().st_size / 1e6)
    return out


def parity(
    hourglass: KeypointHourglass, graph: KeypointGraph, path: str | Path, images: np.ndarray,
    flip_test: bool = False,
) -> dict[str, float]:
    """Max |torch - onnxruntime| per output for ``images`` (N, S, S, 3) uint8 BGR."""
    import onnxruntime as ort

    model = KeypointModel(hourglass.eval(), graph.eval(), flip_test).eval()
    x = np.ascontiguousarray(images.transpose(0, 3, 1, 2), dtype=np.float32)
    with torch.no_grad():
        ref = [t.numpy() for t in model(torch.from_numpy(x))]
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(list(OUTPUT_NAMES), {"image": x})
    return {n: float(np.abs(r - g).max()) for n, r, g in zip(OUTPUT_NAMES, ref, got, strict=True)}
