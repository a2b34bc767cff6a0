"""Training/evaluation data: labelled vehicle crops from the simulator, disk or COCO JSON.

Sources (all yield :class:`LabeledCrop`):

- the simulator in memory, ``rsu.sim.crops.iter_crops`` (imported lazily: ``keypoints``
  does not depend on ``rsu`` at run time);
- ``rsu simulate crops`` output on disk: ``DIR/labels.jsonl`` + ``DIR/images/*.jpg``;
- COCO-keypoints JSON with the rsu 12-keypoint layout, PASCAL3D+ 12-keypoint or
  CarFusion 14-keypoint layouts (mapped by keypoint name when the category lists names,
  else by count).

:func:`make_example` turns one crop into network input + targets, re-cropping it with the
run-time convention of :mod:`keypoints.crop` and applying augmentation (box jitter,
horizontal flip with left/right swap, rotation, photometric changes, low resolution).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from keypoints.crop import DEFAULT_MARGIN, apply_affine, crop_transform
from keypoints.errors import LabelError
from keypoints.schema import (
    KEYPOINT_NAMES,
    NUM_KEYPOINTS,
    VEHICLE_CLASSES,
    VIS_OCCLUDED,
    VIS_OUTSIDE,
    VIS_VISIBLE,
    class_id,
    flip_permutation,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LabeledCrop:
    """One labelled vehicle image (same fields as ``rsu.sim.crops.CropSample``).

    image (H, W, 3) uint8 BGR; keypoints (12, 2) float32 px in that image; visibility
    (12,) int8 (2 visible, 1 occluded, 0 outside/truncated); box (4,) float32 tight
    x1, y1, x2, y2 px; cls one of VEHICLE_CLASSES.
    """

    image: np.ndarray
    keypoints: np.ndarray
    visibility: np.ndarray
    box: np.ndarray
    cls: str

    def __post_init__(self) -> None:
        img = np.asarray(self.image)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise LabelError(f"image must be (H, W, 3) uint8, got {img.shape} {img.dtype}")
        kp = np.asarray(self.keypoints, dtype=np.float32)
        if kp.shape != (NUM_KEYPOINTS, 2):
            raise LabelError(f"keypoints must be ({NUM_KEYPOINTS}, 2), got {kp.shape}")
        vis = np.asarray(self.visibility, dtype=np.int8)
        if vis.shape != (NUM_KEYPOINTS,) or not np.isin(vis, (0, 1, 2)).all():
            raise LabelError(f"visibility must be ({NUM_KEYPOINTS},) of 0/1/2, got {vis}")
        box = np.asarray(self.box, dtype=np.float32).reshape(-1)
        if box.shape != (4,):
            raise LabelError(f"box must have 4 numbers, got {box.shape}")
        class_id(self.cls)  # raises with the valid names
        object.__setattr__(self, "image", img)
        object.__setattr__(self, "keypoints", kp)
        object.__setattr__(self, "visibility", vis)
        object.__setattr__(self, "box", box)

    @classmethod
    def from_sample(cls, sample: Any) -> LabeledCrop:
        """Adopt any object with the CropSample fields (image, keypoints, visibility, box, cls)."""
        return cls(sample.image, sample.keypoints, sample.visibility, sample.box, sample.cls)


# ---------------------------------------------------------------------------- sources


def simulator_crops(n: int, seed: int = 0, size: int = 96) -> Iterator[LabeledCrop]:
    """``n`` crops from the simulator (deterministic given ``seed``)."""
    from rsu.sim.crops import iter_crops  # lazy: training-time dependency only

    for sample in iter_crops(n, seed=seed, size=size):
        yield LabeledCrop.from_sample(sample)


def load_crops_dir(path: str | Path) -> list[LabeledCrop]:
    """Read ``rsu simulate crops`` output: ``path/labels.jsonl`` and the images it names."""
    root = Path(path)
    labels = root / "labels.jsonl"
    if not labels.is_file():
        raise LabelError(f"{labels} not found (expected `rsu simulate crops --out {root}`)")
    out: list[LabeledCrop] = []
    with labels.open() as fh:
        for lineno, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                kp = np.asarray(rec["keypoints"], dtype=np.float32)
                file = root / rec["file"]
                cls_name = rec["class"]
                box = rec["box"]
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
                raise LabelError(f"{labels}:{lineno}: bad label record ({exc})") from exc
            if kp.shape != (NUM_KEYPOINTS, 3):
                raise LabelError(f"{labels}:{lineno}: keypoints must be 12 x [u, v, vis]")
            image = cv2.imread(str(file), cv2.IMREAD_COLOR)
            if image is None:
                raise LabelError(f"{labels}:{lineno}: cannot read image {file}")
            out.append(LabeledCrop(image, kp[:, :2], kp[:, 2].astype(np.int8), box, cls_name))
    return out


#: Source-layout keypoint name (lower case) -> rsu index. PASCAL3D+ "trunk" corners stand
#: in for the back lights; CarFusion "Top" corners are the roof/window corners; CarFusion's
#: Exhaust and Center have no counterpart and are dropped.
NAME_ALIASES: dict[str, int] = {
    # rsu names
    **{n: i for i, n in enumerate(KEYPOINT_NAMES)},
    # PASCAL3D+ car
    "left_back_trunk": 6,
    "right_back_trunk": 7,
    # CarFusion
    "right_front_headlight": 5,
    "left_front_headlight": 4,
    "right_back_headlight": 7,
    "left_back_headlight": 6,
    "right_front_top": 9,
    "left_front_top": 8,
    "right_back_top": 11,
    "left_back_top": 10,
}

#: Keypoint order of the known layouts, used when a COCO category lists no names.
LAYOUTS: dict[str, tuple[str, ...]] = {
    "pascal3d": (
        "left_front_wheel",
        "left_back_wheel",
        "right_front_wheel",
        "right_back_wheel",
        "upper_left_windshield",
        "upper_right_windshield",
        "upper_left_rearwindow",
        "upper_right_rearwindow",
        "left_front_light",
        "right_front_light",
        "left_back_trunk",
        "right_back_trunk",
    ),
    "carfusion": (
        "right_front_wheel",
        "left_front_wheel",
        "right_back_wheel",
        "left_back_wheel",
        "right_front_headlight",
        "left_front_headlight",
        "right_back_headlight",
        "left_back_headlight",
        "exhaust",
        "right_front_top",
        "left_front_top",
        "right_back_top",
        "left_back_top",
        "center",
    ),
}


def layout_mapping(names: Iterable[str]) -> list[int | None]:
    """For each source keypoint name, its rsu index (None when it has no counterpart)."""
    return [NAME_ALIASES.get(n.strip().lower()) for n in names]


def load_coco(
    json_path: str | Path,
    image_root: str | Path | None = None,
    layout: str | None = None,
    default_class: str = "car",
) -> list[LabeledCrop]:
    """Vehicles of a COCO-keypoints file as full-image :class:`LabeledCrop` records.

    ``layout`` ("rsu", "pascal3d", "carfusion") is used only when a category lists no
    keypoint names. COCO visibility 2/1/0 maps onto ours directly. The category name sets
    the class when it is one of VEHICLE_CLASSES, else ``default_class``. Images are kept
    whole (cropping happens in :func:`make_example`); boxes come from ``bbox`` (x, y, w, h).
    """
    path = Path(json_path)
    try:
        doc = json.loads(path.read_text())
        images = {im["id"]: im for im in doc["images"]}
        cats = {c["id"]: c for c in doc["categories"]}
        anns = doc["annotations"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise LabelError(f"{path}: not a COCO keypoints file ({exc})") from exc
    root = Path(image_root) if image_root is not None else path.parent
    cache: dict[int, np.ndarray] = {}
    out: list[LabeledCrop] = []
    for ann in anns:
        cat = cats.get(ann.get("category_id"))
        if cat is None or "keypoints" not in ann:
            continue
        flat = np.asarray(ann["keypoints"], dtype=np.float32).reshape(-1, 3)
        names = cat.get("keypoints")
        if not names:
            if layout == "rsu" or (layout is None and len(flat) == NUM_KEYPOINTS):
                names = KEYPOINT_NAMES
            elif layout in LAYOUTS:
                names = LAYOUTS[layout]
            else:
                raise LabelError(
                    f"{path}: category {cat.get('name')!r} lists no keypoint names; pass "
                    f"layout= one of rsu, {', '.join(LAYOUTS)}"
                )
        mapping = layout_mapping(names)
        if len(mapping) != len(flat):
            raise LabelError(
                f"{path}: annotation {ann.get('id')} has {len(flat)} keypoints, "
                f"layout has {len(mapping)}"
            )
        kp = np.zeros((NUM_KEYPOINTS, 2), np.float32)
        vis = np.zeros(NUM_KEYPOINTS, np.int8)
        for src, dst in enumerate(mapping):
            if dst is not None and flat[src, 2] > 0:
                kp[dst] = flat[src, :2]
                vis[dst] = int(flat[src, 2])
        im = images[ann["image_id"]]
        if ann["image_id"] not in cache:
            img = cv2.imread(str(root / im["file_name"]), cv2.IMREAD_COLOR)
            if img is None:
                raise LabelError(f"{path}: cannot read image {root / im['file_name']}")
            cache[ann["image_id"]] = img
        x, y, w, h = (float(v) for v in ann["bbox"])
        name = cat.get("name", default_class)
        cls_name = name if name in VEHICLE_CLASSES else default_class
        out.append(LabeledCrop(cache[ann["image_id"]], kp, vis, [x, y, x + w, y + h], cls_name))
    return out


# --------------------------------------------------------------------- data specs


def load_source(spec: str, cache_dir: Path | None = None, sim_size: int = 96) -> list[LabeledCrop]:
    """Crops for one ``--data`` spec (see module docstring)."""
    if spec.startswith("sim:"):
        parts = spec.split(":")
        try:
            n = int(parts[1])
            seed = int(parts[2]) if len(parts) > 2 else 0
        except (IndexError, ValueError):
            raise LabelError(f"bad data spec {spec!r}; expected sim:N[:SEED]") from None
        cache = cache_dir / f"sim_{n}_{seed}_{sim_size}.npz" if cache_dir else None
        if cache is not None and cache.is_file():
            return _load_cache(cache)
        crops = list(
            tqdm(
                simulator_crops(n, seed=seed, size=sim_size),
                total=n,
                desc=f"sim {seed}",
                leave=False,
                disable=None,  # progress only on a terminal
            )
        )
        if cache is not None:
            _save_cache(crops, cache)
        return crops
    if spec.startswith("coco:"):
        parts = spec[5:].split(":")
        layout = parts[1] if len(parts) > 1 and parts[1] else None
        root = parts[2] if len(parts) > 2 else None
        return load_coco(parts[0], image_root=root, layout=layout)
    path = Path(spec)
    if path.is_dir():
        return load_crops_dir(path)
    raise LabelError(f"data spec {spec!r} is neither sim:N[:SEED], coco:FILE nor a crops folder")


def _save_cache(crops: Sequence[LabeledCrop], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        path,
        image=np.stack([c.image for c in crops]),
        keypoints=np.stack([c.keypoints for c in crops]),
        visibility=np.stack([c.visibility for c in crops]),
        box=np.stack([c.box for c in crops]),
        cls=np.array([c.cls for c in crops]),
    )


def _load_cache(path: Path) -> list[LabeledCrop]:
    with np.load(path) as z:  # each z[key] decompresses the whole array: read once
        arrays = {k: z[k] for k in ("image", "keypoints", "visibility", "box", "cls")}
    return [
        LabeledCrop(
            arrays["image"][i],
            arrays["keypoints"][i],
            arrays["visibility"][i],
            arrays["box"][i],
            str(arrays["cls"][i]),
        )
        for i in range(len(arrays["cls"]))
    ]


def load_sources(specs: Sequence[str], cache_dir: Path | None, sim_size: int) -> list[LabeledCrop]:
    crops: list[LabeledCrop] = []
    for s in specs:
        crops += load_source(s, cache_dir, sim_size)
    if not crops:
        raise LabelError(f"no training crops in {list(specs)}")
    return crops


# ------------------------------------------------------------------ examples, targets


@dataclass(frozen=True)
class Augment:
    """Augmentation strengths; ``Augment.none()`` for evaluation.

    Aimed at real roadside cameras: detector boxes that are off by a few per cent, small
    far-away vehicles (down-sampled then up-sampled), colour casts, grey/IR-like frames,
    blur, sensor noise and JPEG artefacts.
    """

    box_shift: float = 0.06  # of the box's longer side
    box_scale: float = 0.10  # relative
    rotate_deg: float = 8.0
    flip: float = 0.5
    # the simulator already renders sensor effects at native resolution; these add more
    low_res: float = 0.2  # probability of down/up-sampling to 12..40 px
    gray: float = 0.15
    blur: float = 0.15
    noise: float = 0.2
    jpeg: float = 0.15
    photometric: bool = True

    @classmethod
    def none(cls) -> Augment:
        return cls(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False)


def make_example(
    crop: LabeledCrop,
    size: int,
    rng: np.random.Generator | None = None,
    augment: Augment | None = None,
    margin: float = DEFAULT_MARGIN,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, int]:
    """Network input and labels for one crop, framed with the run-time crop convention.

    Returns (image (size, size, 3) uint8 BGR, keypoints (12, 2) float32 crop px,
    visibility (12,) int8, box_side_px (longer side of the tight box in crop px, the PCK
    length L), class id). Keypoints that leave the crop become visibility 0.
    """
    aug = augment or Augment.none()
    rng = rng or np.random.default_rng(0)
    box = crop.box.astype(np.float64)
    side = max(box[2] - box[0], box[3] - box[1])
    if aug.box_shift or aug.box_scale:
        c = (box[:2] + box[2:]) / 2 + rng.normal(0, aug.box_shift, 2) * side
        half = (box[2:] - box[:2]) / 2 * np.exp(rng.normal(0, aug.box_scale, 2))
        jbox = np.concatenate([c - half, c + half])
    else:
        jbox = box
    a = crop_transform(jbox, size, margin)
    if aug.rotate_deg:
        rot = cv2.getRotationMatrix2D(
            ((size - 1) / 2, (size - 1) / 2), rng.normal(0, aug.rotate_deg), 1.0
        )
        a = rot @ np.vstack([a, [0, 0, 1]])
    kp = crop.keypoints.astype(np.float64)
    vis = crop.visibility.copy()
    flip = aug.flip > 0 and rng.random() < aug.flip
    if flip:
        a = np.array([[-1.0, 0.0, size - 1.0], [0.0, 1.0, 0.0]]) @ np.vstack([a, [0, 0, 1]])
    image = cv2.warpAffine(
        crop.image, a, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    kp = apply_affine(kp, a)
    corners = apply_affine(np.array([box[:2], [box[2], box[1]], box[2:], [box[0], box[3]]]), a)
    box_side = float(max(np.ptp(corners[:, 0]), np.ptp(corners[:, 1])))
    if flip:
        perm = list(flip_permutation())
        kp, vis = kp[perm], vis[perm]
    inside = (
        (kp[:, 0] >= -0.5)
        & (kp[:, 0] <= size - 0.5)
        & (kp[:, 1] >= -0.5)
        & (kp[:, 1] <= size - 0.5)
    )
    vis = np.where(inside, vis, VIS_OUTSIDE).astype(np.int8)
    if aug.photometric:
        image = _photometric(image, rng, aug)
    return image, kp.astype(np.float32), vis, box_side, class_id(crop.cls)


def _photometric(image: np.ndarray, rng: np.random.Generator, aug: Augment) -> np.ndarray:
    size = image.shape[0]
    img = image.astype(np.float32)
    gain = rng.uniform(0.6, 1.4) * rng.uniform(0.85, 1.15, 3)  # brightness x colour cast
    mean = img.mean()
    img = (img - mean) * rng.uniform(0.6, 1.4) + mean  # contrast
    img = img * gain + rng.uniform(-25, 25)
    if rng.random() < aug.gray:
        img = np.repeat(img.mean(axis=2, keepdims=True), 3, axis=2)
    img = np.clip(img, 0, 255).astype(np.uint8)
    if rng.random() < aug.low_res:
        small = int(rng.integers(12, 41))
        img = cv2.resize(
            cv2.resize(img, (small, small), interpolation=cv2.INTER_AREA),
            (size, size),
            interpolation=cv2.INTER_LINEAR,
        )
    if rng.random() < aug.blur:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.5, 1.5))
    if rng.random() < aug.noise:
        img = np.clip(img + rng.normal(0, rng.uniform(2, 10), img.shape), 0, 255).astype(np.uint8)
    if rng.random() < aug.jpeg:
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(20, 70))])
        if ok:
            img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return img


def heatmap_targets(
    keypoints: np.ndarray,
    visibility: np.ndarray,
    size: int,
    stride: int,
    sigma: float = 1.0,
    occluded_peak: float = 0.5,
) -> np.ndarray:
    """Gaussian heat maps (12, size/stride, size/stride) float32 for the hourglass.

    Peak 1 at visible keypoints, ``occluded_peak`` at occluded ones (so the peak height
    carries a visibility cue for the graph network), none for keypoints outside the crop.
    ``sigma`` in heat-map cells.
    """
    hs = size // stride
    cells = (np.asarray(keypoints, np.float32) - (stride - 1) / 2) / stride  # (12, 2)
    g = np.arange(hs, dtype=np.float32)
    gx = np.exp(-((g[None, :] - cells[:, :1]) ** 2) / (2 * sigma**2))  # (12, W)
    gy = np.exp(-((g[None, :] - cells[:, 1:]) ** 2) / (2 * sigma**2))  # (12, H)
    peak = np.select(
        [visibility == VIS_VISIBLE, visibility == VIS_OCCLUDED], [1.0, occluded_peak], 0.0
    ).astype(np.float32)
    return gy[:, :, None] * gx[:, None, :] * peak[:, None, None]


def stack_examples(
    crops: Iterable[LabeledCrop],
    size: int,
    rng: np.random.Generator | None = None,
    augment: Augment | None = None,
) -> dict[str, np.ndarray]:
    """Batch of :func:`make_example` outputs as arrays: image (N,S,S,3) uint8, keypoints
    (N,12,2), visibility (N,12), box_side (N,), class_id (N,)."""
    cols: dict[str, list] = {
        k: [] for k in ("image", "keypoints", "visibility", "box_side", "class_id")
    }
    for c in crops:
        for k, v in zip(cols, make_example(c, size, rng, augment), strict=True):
            cols[k].append(v)
    return {
        "image": np.stack(cols["image"])
        if cols["image"]
        else np.zeros((0, size, size, 3), np.uint8),
        "keypoints": np.asarray(cols["keypoints"], np.float32).reshape(-1, NUM_KEYPOINTS, 2),
        "visibility": np.asarray(cols["visibility"], np.int8).reshape(-1, NUM_KEYPOINTS),
        "box_side": np.asarray(cols["box_side"], np.float32),
        "class_id": np.asarray(cols["class_id"], np.int64),
    }
