"""Training of the shipped road-user detector (torch; training only, never at run time).

A small CenterNet ("objects as points"): a stride-32 backbone of strided 3×3 convolutions
and depthwise-separable residual blocks, a feature pyramid merged top-down to stride 4,
and two heads at stride 4: a per-class centre heat map (vehicle, pedestrian) and a
4-channel regression (log width, log height in output cells, sub-cell centre offset).
Heat-map targets are elliptical Gaussians sized by the box (TTFNet: σ = 0.54·side/6),
trained with the penalty-reduced focal loss; regression with L1 at the centre cell and,
with ``giou_weight`` > 0 (the shipped model from step 6000 on), a dense GIoU loss on the
box every cell near a centre predicts (TTFNet).
Road users too hidden or too small to be asked for (:mod:`rsu.detect.simframes`) are
*ignored*: their area carries no heat-map loss either way.

The exported ONNX graph takes (1, 3, 320, 576) float32 BGR / 255 and returns ``peaks``
(1, C, 80, 144): the heat map kept only at its 3×3 local maxima (the CenterNet NMS, done in
the graph so run time decodes a sparse map), and ``reg`` (1, 4, 80, 144).
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from rsu.detect.simframes import DET_CLASSES, FRAME_SIZE, STRIDE, FrameSet, FrameTargets

log = logging.getLogger(__name__)



def _cbr(cin: int, cout: int, k: int = 3, s: int = 1, groups: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, s, k // 2, groups=groups, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class _DWBlock(nn.Module):
    """Depthwise 3×3 + pointwise 1×1 with a residual connection."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.dw = _cbr(c, c, 3, 1, groups=c)
        self.pw = nn.Sequential(nn.Conv2d(c, c, 1, bias=False), nn.BatchNorm2d(c))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.pw(self.dw(x)))


def _sep(c: int) -> nn.Sequential:
    return nn.Sequential(_cbr(c, c, 3, 1, groups=c), _cbr(c, c, 1))


class CenterNetSmall(nn.Module):
    """See the module docstring; ``forward`` returns raw (logit) heat map and regression."""

    def __init__(self, n_classes: int = len(DET_CLASSES), widths: tuple[int, ...] = (16, 32, 48,
                 64, 96), head: int = 32) -> None:
        super().__init__()
        w1, w2, w3, w4, w5 = widths
        self.stem = _cbr(3, w1, 3, 2)
        self.s2 = nn.Sequential(_cbr(w1, w2, 3, 2), _DWBlock(w2))
        self.s3 = nn.Sequential(_cbr(w2, w3, 3, 2), _DWBlock(w3), _DWBlock(w3))
        self.s4 = nn.Sequential(_cbr(w3, w4, 3, 2), _DWBlock(w4), _DWBlock(w4))
        self.s5 = nn.Sequential(_cbr(w4, w5, 3, 2), _DWBlock(w5), _DWBlock(w5))
        self.lat = nn.ModuleList([_cbr(c, head, 1) for c in (w2, w3, w4, w5)])
        self.smooth = nn.ModuleList([_sep(head) for _ in range(3)])
        self.hm = nn.Sequential(_sep(head), nn.Conv2d(head, n_classes, 1))
        self.reg = nn.Sequential(_sep(head), nn.Conv2d(head, 4, 1))
        nn.init.constant_(self.hm[-1].bias, -2.19)  # prior 0.1: stable focal-loss start
        self.widths, self.head, self.n_classes = widths, head, n_classes

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c2 = self.s2(self.stem(x))
        c3 = self.s3(c2)
        c4 = self.s4(c3)
        c5 = self.s5(c4)
        p = self.lat[3](c5)
        for lat, sm, c in zip(self.lat[2::-1], self.smooth, (c4, c3, c2), strict=True):
            p = sm(lat(c) + F.interpolate(p, size=c.shape[-2:], mode="nearest"))
        return self.hm(p), self.reg(p)


class ExportWrapper(nn.Module):
    """BGR / 255 in; ``peaks`` (sigmoid heat map at 3×3 maxima) and ``reg`` out."""

    def __init__(self, net: CenterNetSmall) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        hm, reg = self.net(x)
        hm = torch.sigmoid(hm)
        keep = (F.max_pool2d(hm, 3, 1, 1) == hm).to(hm.dtype)
        return hm * keep, reg


# --- targets and augmentation -----------------------------------------------------------

#: dense box regression: cells whose Gaussian value is at least this regress their box
DENSE_MIN_G = 0.3


def build_targets(boxes: np.ndarray, cls: np.ndarray, ignore: np.ndarray,
                  out_hw: tuple[int, int], n_classes: int) -> dict[str, np.ndarray]:
    """Heat map (C, h, w), loss weight (C, h, w), centre cells (K,) and regression (K, 4);
    for the dense box loss, the cells around each centre (M,) with their box (M, 4; x1, y1,
    x2, y2 in cells) and weight (M,; the Gaussian, summing to 1 per road user; a cell
    shared by two belongs to the smaller).

    ``boxes`` in input pixels; ignored users zero the weight inside their box (all classes).
    """
    h, w = out_hw
    hm = np.zeros((n_classes, h, w), np.float32)
    weight = np.ones((n_classes, h, w), np.float32)
    idx, reg = [], []
    owner = np.full((h, w), -1, np.int64)  # dense regression: the road user of each cell
    owner_g = np.zeros((h, w), np.float32)
    dense_boxes: list[np.ndarray] = []
    ys, xs = np.arange(h, dtype=np.float32)[:, None], np.arange(w, dtype=np.float32)[None, :]
    cells = boxes / STRIDE
    order = np.argsort(-(cells[:, 2] - cells[:, 0]) * (cells[:, 3] - cells[:, 1]), kind="stable")
    for b, c, ig in zip(cells[order], cls[order], ignore[order], strict=True):
        bw, bh = b[2] - b[0], b[3] - b[1]
        if bw <= 0.25 or bh <= 0.25:
            continue
        if ig:
            x1, y1 = max(int(b[0]), 0), max(int(b[1]), 0)
            x2, y2 = min(math.ceil(b[2]), w), min(math.ceil(b[3]), h)
            weight[:, y1:y2, x1:x2] = 0.0
            continue
        cx, cy = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
        ix, iy = int(cx), int(cy)
        if not (0 <= ix < w and 0 <= iy < h):
            continue
        sx, sy = max(0.54 * bw / 6, 0.5), max(0.54 * bh / 6, 0.5)
        g = np.exp(-((xs - ix) ** 2) / (2 * sx**2) - ((ys - iy) ** 2) / (2 * sy**2))
        hm[c] = np.maximum(hm[c], g)
        hm[c, iy, ix] = 1.0
        idx.append(int(c) * h * w + iy * w + ix)
        reg.append([math.log(bw), math.log(bh), cx - ix, cy - iy])
        # larger users come first, so a smaller one overwrites the cells the two share
        mine = g >= DENSE_MIN_G
        mine[iy, ix] = True
        owner[mine] = len(dense_boxes)
        owner_g[mine] = g[mine]
        dense_boxes.append(np.array(b, np.float32))
    # An ignored region never cancels a real target's peak.
    weight = np.maximum(weight, (hm == 1.0).astype(np.float32))
    dcell = np.flatnonzero(owner.ravel() >= 0)
    down = owner.ravel()[dcell]
    dw = owner_g.ravel()[dcell].astype(np.float64)
    if len(dcell):
        dw = dw / np.bincount(down, weights=dw)[down]
    return {"hm": hm, "weight": weight, "idx": np.array(idx, np.int64),
            "reg": np.array(reg, np.float32).reshape(-1, 4),
            "dense_idx": dcell.astype(np.int64),
            "dense_box": (np.stack(dense_boxes)[down] if len(dcell)
                          else np.zeros((0, 4), np.float32)).astype(np.float32),
            "dense_w": dw.astype(np.float32)}


def augment(img: np.ndarray, tg: FrameTargets, rng: np.random.Generator,
            crop: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Random scale (0.75-1.35), crop to ``crop`` (W, H), flip, photometric noise."""
    s = float(rng.uniform(0.75, 1.35))
    h0, w0 = img.shape[:2]
    im = cv2.resize(img, (round(w0 * s), round(h0 * s)), interpolation=cv2.INTER_LINEAR)
    boxes = tg.boxes * s
    cw, ch = crop
    hh, ww = im.shape[:2]
    canvas = np.full((max(ch, hh), max(cw, ww), 3), 114, np.uint8)
    canvas[:hh, :ww] = im
    x0 = int(rng.integers(0, max(ww - cw, 0) + 1))
    y0 = int(rng.integers(0, max(hh - ch, 0) + 1))
    im = canvas[y0 : y0 + ch, x0 : x0 + cw]
    boxes = boxes - [x0, y0, x0, y0]
    full = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    boxes = np.column_stack([boxes[:, 0].clip(0, cw), boxes[:, 1].clip(0, ch),
                             boxes[:, 2].clip(0, cw), boxes[:, 3].clip(0, ch)])
    kept = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    inside = kept > 0
    # Mostly cut off by the crop: not a fair target, ignore it.
    ignore = tg.ignore | (kept < 0.35 * np.maximum(full, 1e-6))
    if rng.uniform() < 0.5:
        im = im[:, ::-1]
        boxes = np.column_stack([cw - boxes[:, 2], boxes[:, 1], cw - boxes[:, 0], boxes[:, 3]])
    im = im.astype(np.float32)
    im = im * rng.uniform(0.65, 1.35) + rng.uniform(-30, 30)
    im = im * rng.uniform(0.92, 1.08, size=3)
    if rng.uniform() < 0.3:
        im = im + rng.normal(0, rng.uniform(1, 7), im.shape)
    if rng.uniform() < 0.2:
        im = cv2.GaussianBlur(im, (0, 0), rng.uniform(0.5, 1.3))
    if rng.uniform() < 0.05:
        im = np.repeat(im.mean(axis=2, keepdims=True), 3, axis=2)
    im = np.ascontiguousarray(im.clip(0, 255), np.float32)
    return im, boxes[inside], tg.cls[inside], ignore[inside]


def focal_loss(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss (α = 2, β = 4), normalised by the peaks."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1.0).float()
    neg = (1.0 - pos) * weight
    pos_loss = torch.log(p) * (1 - p) ** 2 * pos
    neg_loss = torch.log(1 - p) * p**2 * (1 - target) ** 4 * neg
    n = pos.sum().clamp(min=1.0)
    return -(pos_loss.sum() + neg_loss.sum()) / n


# --- training ---------------------------------------------------------------------------

@dataclass
class DetTrainConfig:
    steps: int = 3000
    batch: int = 16
    lr: float = 3e-3
    weight_decay: float = 1e-4
    crop: tuple[int, int] = (320, 320)
    seed: int = 0
    threads: int = 1
    max_minutes: float | None = None
    widths: tuple[int, ...] = (16, 32, 48, 64, 96)
    head: int = 32
    #: weight of the dense GIoU box loss (0: L1 at the centre cell only, as trained to
    #: step 6000)
    giou_weight: float = 0.0


def _batch(frames: FrameSet, order: np.ndarray, rng: np.random.Generator,
           cfg: DetTrainConfig, nc: int) -> tuple[torch.Tensor, ...]:
    imgs, hms, wts, idxs, regs = [], [], [], [], []
    d_idx, d_box, d_w = [], [], []
    out_hw = (cfg.crop[1] // STRIDE, cfg.crop[0] // STRIDE)
    for b, i in enumerate(order):
        im, boxes, cls, ig = augment(frames.image(int(i)), frames.targets[int(i)], rng, cfg.crop)
        t = build_targets(boxes, cls, ig, out_hw, nc)
        imgs.append(im.transpose(2, 0, 1) / 255.0)
        hms.append(t["hm"])
        wts.append(t["weight"])
        idxs.append(t["idx"] + b * nc * out_hw[0] * out_hw[1])
        regs.append(t["reg"])
        d_idx.append(t["dense_idx"] + b * out_hw[0] * out_hw[1])
        d_box.append(t["dense_box"])
        d_w.append(t["dense_w"])
    dense = (torch.from_numpy(np.concatenate(d_idx)), torch.from_numpy(np.concatenate(d_box)),
             torch.from_numpy(np.concatenate(d_w)))
    return (torch.from_numpy(np.stack(imgs)).float(), torch.from_numpy(np.stack(hms)),
            torch.from_numpy(np.stack(wts)), torch.from_numpy(np.concatenate(idxs)),
            torch.from_numpy(np.concatenate(regs)), *dense)


def _reg_loss(reg: torch.Tensor, idx: torch.Tensor, target: torch.Tensor, nc: int) -> torch.Tensor:
    if idx.numel() == 0:
        return reg.sum() * 0.0
    b, _, h, w = reg.shape
    cell = idx % (nc * h * w)
    cell = cell % (h * w)
    bi = idx // (nc * h * w)
    flat = reg.permute(0, 2, 3, 1).reshape(b * h * w, 4)
    pred = flat[bi * h * w + cell]
    return F.l1_loss(pred, target, reduction="mean")


def decode_cells(reg: torch.Tensor, cell: torch.Tensor) -> torch.Tensor:
    """Boxes (M, 4; x1, y1, x2, y2 in cells) that ``reg`` (B, 4, h, w) predicts at the
    flat cells ``cell`` (M,; b·h·w + y·w + x), as the run-time decoder reads them."""
    b, _, h, w = reg.shape
    flat = reg.permute(0, 2, 3, 1).reshape(b * h * w, 4)[cell]
    x = (cell % w).to(flat.dtype)
    y = ((cell // w) % h).to(flat.dtype)
    bw = torch.exp(flat[:, 0].clamp(-4.0, 6.0))
    bh = torch.exp(flat[:, 1].clamp(-4.0, 6.0))
    cx, cy = x + flat[:, 2], y + flat[:, 3]
    return torch.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], dim=1)


def giou_loss(pred: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Σ weight·(1 − GIoU) over boxes (M, 4) normalised by Σ weight (0 without boxes)."""
    if pred.numel() == 0:
        return pred.sum() * 0.0
    ix1 = torch.maximum(pred[:, 0], target[:, 0])
    iy1 = torch.maximum(pred[:, 1], target[:, 1])
    ix2 = torch.minimum(pred[:, 2], target[:, 2])
    iy2 = torch.minimum(pred[:, 3], target[:, 3])
    inter = (ix2 - ix1).clamp(min=0) * (iy2 - iy1).clamp(min=0)
    ap = (pred[:, 2] - pred[:, 0]) * (pred[:, 3] - pred[:, 1])
    at = (target[:, 2] - target[:, 0]) * (target[:, 3] - target[:, 1])
    union = ap + at - inter
    iou = inter / union.clamp(min=1e-6)
    ex = (torch.maximum(pred[:, 2], target[:, 2]) - torch.minimum(pred[:, 0], target[:, 0]))
    ey = (torch.maximum(pred[:, 3], target[:, 3]) - torch.minimum(pred[:, 1], target[:, 1]))
    hull = (ex * ey).clamp(min=1e-6)
    giou = iou - (hull - union) / hull
    return ((1.0 - giou) * weight).sum() / weight.sum().clamp(min=1e-6)


def train_detector(frames: FrameSet, out: str | Path, cfg: DetTrainConfig,
                   val: FrameSet | None = None, *, progress: bool = True,
                   until_step: int | None = None) -> dict:
    """Train on ``frames``; write ``OUT/detector.pt`` and ``OUT/detector.onnx``; summary.

    Resumes from ``OUT/checkpoint.pt`` when there is one. ``until_step`` pauses the
    schedule there (checkpointed), so a run can pick up frames generated meanwhile.
    """
    from tqdm import tqdm

    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    rng = np.random.default_rng(cfg.seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    nc = len(DET_CLASSES)
    net = CenterNetSmall(nc, cfg.widths, cfg.head)
    ckpt = out / "checkpoint.pt"
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.steps,
                                                pct_start=0.1)
    start = 0
    if ckpt.is_file():
        ck = torch.load(ckpt, weights_only=False)
        net.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        start = int(ck["step"])
        if ck.get("sched_for", ck["sched"].get("total_steps")) == cfg.steps:
            sched = torch.optim.lr_scheduler.OneCycleLR(
                opt, max_lr=cfg.lr, total_steps=ck["sched"]["total_steps"], pct_start=0.1)
            sched.load_state_dict(ck["sched"])
        else:  # step count changed: a fresh one-cycle schedule over the remaining steps
            log.warning("step count changed since the checkpoint; new LR schedule")
            for g in opt.param_groups:
                g.pop("initial_lr", None)
            sched = torch.optim.lr_scheduler.OneCycleLR(
                opt, max_lr=cfg.lr, total_steps=max(cfg.steps - start, 1), pct_start=0.05)
        log.info("resumed from %s at step %d", ckpt, start)
    hist_path = out / "history.json"
    history = json.loads(hist_path.read_text()) if start and hist_path.is_file() else []
    t0 = time.perf_counter()
    net.train()
    end = cfg.steps if until_step is None else min(until_step, cfg.steps)
    bar = tqdm(range(start, end), desc="detector", disable=not progress)
    run = {"hm": 0.0, "reg": 0.0, "giou": 0.0}
    for step in bar:
        order = rng.integers(0, len(frames), cfg.batch)
        x, hm_t, wt, idx, reg_t, d_idx, d_box, d_w = _batch(frames, order, rng, cfg, nc)
        hm, reg = net(x)
        l_hm = focal_loss(hm, hm_t, wt)
        l_reg = _reg_loss(reg, idx, reg_t, nc)
        loss = l_hm + l_reg
        l_giou = torch.zeros(())
        if cfg.giou_weight > 0:
            # every cell near a centre regresses the whole box (TTFNet), scored as the
            # decoder reads it: a peak one cell off still gives the right box
            l_giou = giou_loss(decode_cells(reg, d_idx), d_box, d_w)
            loss = loss + cfg.giou_weight * l_giou
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        opt.step()
        sched.step()
        run = {"hm": 0.98 * run["hm"] + 0.02 * float(l_hm.detach()),
               "reg": 0.98 * run["reg"] + 0.02 * float(l_reg.detach()),
               "giou": 0.98 * run["giou"] + 0.02 * float(l_giou.detach())}
        bar.set_postfix(hm=f"{run['hm']:.3f}", reg=f"{run['reg']:.3f}")
        last = step + 1 == end
        over = cfg.max_minutes is not None and (time.perf_counter() - t0) / 60 > cfg.max_minutes
        if (step + 1) % 250 == 0 or last or over:
            torch.save({"model": net.state_dict(), "opt": opt.state_dict(),
                        "sched": sched.state_dict(), "sched_for": cfg.steps,
                        "step": step + 1}, ckpt)
            history.append({"step": step + 1, "loss": dict(run),
                            "minutes": (time.perf_counter() - t0) / 60})
            hist_path.write_text(json.dumps(history))
            log.info("step %d: %s", step + 1, history[-1])
        if over:
            log.warning("stopping after step %d: time budget %.0f min", step + 1,
                        cfg.max_minutes)
            break
    net.eval()
    torch.save({"model": net.state_dict(), "config": asdict(cfg)}, out / "detector.pt")
    onnx_path = export_onnx(net, out / "detector.onnx")
    summary: dict = {"frames": len(frames), "config": asdict(cfg), "history": history,
                     "onnx": str(onnx_path)}
    if val is not None:
        from rsu.detect.centernet import CenterNetDetector, score_frames

        summary["val"] = score_frames(CenterNetDetector(onnx_path), val)
        log.info("validation: %s", summary["val"])
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def export_onnx(net: CenterNetSmall, path: str | Path, *, box_y_scale: float = 1.0) -> Path:
    """Export with the in-graph 3×3 peak NMS (see the module docstring); ``box_y_scale``
    goes into the model's metadata (:data:`rsu.detect.centernet.BOX_Y_SCALE_KEY`): 1.0 for
    a model trained on the per-axis targets ``rsu.detect.simframes`` writes now."""
    path = Path(path)
    wrapper = ExportWrapper(net).eval()
    w, h = FRAME_SIZE
    dummy = torch.zeros(1, 3, h, w)
    torch.onnx.export(wrapper, (dummy,), str(path), input_names=["images"],
                      output_names=["peaks", "reg"], opset_version=17, dynamo=False)
    set_box_y_scale(path, box_y_scale)
    return path


def set_box_y_scale(path: str | Path, value: float) -> None:
    """Write ``value`` as the ONNX model's ``rsu.box_y_scale`` metadata, in place (the
    weights are untouched). The shipped model carries 1.0125: it was trained on frame
    targets scaled by the x factor in both axes (DETECTOR_CARD.md, "Box y scale")."""
    import onnx

    from rsu.detect.centernet import BOX_Y_SCALE_KEY

    model = onnx.load(str(path))
    props = [p for p in model.metadata_props if p.key != BOX_Y_SCALE_KEY]
    del model.metadata_props[:]
    model.metadata_props.extend(props)
    entry = model.metadata_props.add()
    entry.key, entry.value = BOX_Y_SCALE_KEY, f"{float(value):.6g}"
    onnx.save(model, str(path))
