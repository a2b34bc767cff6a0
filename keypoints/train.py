"""Training of the hourglass + keypoint graph network (torch, CPU-friendly, resumable).

Two stages, both validated with PCK every epoch:

1. hourglass: heat-map MSE (the seed's loss) on every stack + a soft-argmax coordinate
   loss (so the decoded position is unbiased) + class cross-entropy;
2. graph network on the frozen hourglass' outputs for augmented training crops:
   visibility cross-entropy + location L1; inputs are jittered and some nodes corrupted
   so it learns to repair the hourglass' failures, not to copy them.

Data sources (``--data``, repeatable): ``sim:N[:SEED]`` (the simulator in memory),
a directory written by ``rsu simulate crops``, or ``coco:FILE.json[:LAYOUT[:IMAGE_ROOT]]``.
The simulator's crops are cached in the output folder, so a resumed run sees the same
data. Checkpoints: ``OUT/checkpoint.pt`` after every epoch (``--resume`` continues),
the final model in ``OUT/model.pt`` (then ``keypoints.export`` writes the ONNX file).
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F
from tqdm import tqdm

from keypoints.data import Augment, LabeledCrop, heatmap_targets, load_sources, stack_examples
from keypoints.errors import ModelError
from keypoints.eval import pck_report
from keypoints.gnn import GraphConfig, KeypointGraph, denormalise_xy, normalise_xy
from keypoints.hourglass import HourglassConfig, KeypointHourglass
from keypoints.schema import VIS_OCCLUDED, VIS_OUTSIDE

log = logging.getLogger(__name__)


@dataclass
class TrainConfig:
    """Everything a run needs; saved beside the checkpoints."""

    data: list[str] = field(default_factory=lambda: ["sim:12000"])
    val_data: list[str] = field(default_factory=lambda: ["sim:1000:1000003"])
    out: str = "runs/keypoints"
    epochs: int = 8
    gnn_epochs: int = 40
    gnn_passes: int = 2  # augmented passes over the training set that feed the GNN
    batch: int = 32
    lr: float = 2e-3
    weight_decay: float = 1e-4
    seed: int = 0
    threads: int = 2
    sim_size: int = 96
    hourglass: HourglassConfig = field(default_factory=HourglassConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    max_minutes: float | None = None  # stop stage 1 early to fit a time budget
    #: model.pt to start both networks from (a fine-tune; ``keypoints.onnx_import``
    #: rebuilds one from an exported model) instead of random weights
    init: str | None = None
    gnn_lr: float = 1e-3  # peak learning rate of stage 2 (lower for a fine-tune)

    def to_dict(self) -> dict:
        return asdict(self)


# ---------------------------------------------------------------------------- data


def to_tensors(batch: dict[str, np.ndarray], stride: int | None = None) -> dict[str, torch.Tensor]:
    out = {
        "image": torch.from_numpy(batch["image"]).permute(0, 3, 1, 2).float(),
        "keypoints": torch.from_numpy(batch["keypoints"]),
        "visibility": torch.from_numpy(batch["visibility"].astype(np.int64)),
        "box_side": torch.from_numpy(batch["box_side"]),
        "class_id": torch.from_numpy(batch["class_id"]),
    }
    if stride is not None:
        size = batch["image"].shape[1]
        out["heat"] = torch.from_numpy(
            np.stack(
                [
                    heatmap_targets(k, v, size, stride)
                    for k, v in zip(batch["keypoints"], batch["visibility"], strict=True)
                ]
            )
        )
    return out


# ---------------------------------------------------------------------------- stage 1


def hourglass_loss(out: dict, t: dict[str, torch.Tensor], stride: int) -> tuple[torch.Tensor, dict]:
    heat = sum(((h - t["heat"]) ** 2).sum(dim=(2, 3)).mean() for h in out["heatmaps"])
    labelled = (t["visibility"] >= VIS_OCCLUDED).float()
    err = F.smooth_l1_loss(out["xy"] / stride, t["keypoints"] / stride, reduction="none").sum(-1)
    coord = (err * labelled).sum() / labelled.sum().clamp(min=1.0)
    cls = F.cross_entropy(out["class_logits"], t["class_id"])
    loss = heat + coord + 0.5 * cls
    return loss, {"heat": heat.item(), "coord": coord.item(), "cls": cls.item()}


@torch.no_grad()
def run_hourglass(
    model: KeypointHourglass, images: np.ndarray, batch: int = 128
) -> dict[str, np.ndarray]:
    """Eval-mode hourglass outputs for (N, S, S, 3) uint8 images: xy, conf, class_prob."""
    model.eval()
    cols: dict[str, list[np.ndarray]] = {"xy": [], "conf": [], "class_prob": []}
    for i in range(0, len(images), batch):
        x = torch.from_numpy(images[i : i + batch]).permute(0, 3, 1, 2).float()
        o = model(x)
        cols["xy"].append(o["xy"].numpy())
        cols["conf"].append(o["conf"].numpy())
        cols["class_prob"].append(torch.softmax(o["class_logits"], -1).numpy())
    return {k: np.concatenate(v) for k, v in cols.items()}


def validate_hourglass(model: KeypointHourglass, val: dict[str, np.ndarray]) -> dict:
    o = run_hourglass(model, val["image"])
    rep = pck_report(o["xy"], val["keypoints"], val["visibility"], val["box_side"])
    rep["class_accuracy"] = float((o["class_prob"].argmax(1) == val["class_id"]).mean())
    return rep


# ---------------------------------------------------------------------------- stage 2


def gnn_inputs(hg: dict[str, np.ndarray], size: int) -> dict[str, torch.Tensor]:
    return {
        "xy_norm": normalise_xy(torch.from_numpy(hg["xy"]), size),
        "conf": torch.from_numpy(hg["conf"]),
        "class_prob": torch.from_numpy(hg["class_prob"]),
    }


def gnn_loss(out: dict, xy_t: torch.Tensor, vis_t: torch.Tensor) -> tuple[torch.Tensor, dict]:
    ce = F.cross_entropy(out["vis_logits"].reshape(-1, 3), vis_t.reshape(-1))
    # keypoints outside the crop still have a true position; weight them lightly
    w = torch.where(vis_t == VIS_OUTSIDE, 0.1, 1.0)
    err = (out["xy_norm"] - xy_t.clamp(-2.0, 2.0)).abs().sum(-1)
    loc = (err * w).sum() / w.sum()
    return ce + 10.0 * loc, {"vis_ce": ce.item(), "loc": loc.item()}


def corrupt(x: dict[str, torch.Tensor], gen: torch.Generator) -> dict[str, torch.Tensor]:
    """Jitter every node a little and replace ~10 % of nodes by junk (low-confidence)."""
    xy = x["xy_norm"] + 0.01 * torch.randn(x["xy_norm"].shape, generator=gen)
    junk = torch.rand(x["conf"].shape, generator=gen) < 0.1
    rand_xy = torch.rand(xy.shape, generator=gen) * 2 - 1
    xy = torch.where(junk[..., None], rand_xy, xy)
    conf = torch.where(junk, x["conf"] * 0.3, x["conf"])
    return {"xy_norm": xy, "conf": conf, "class_prob": x["class_prob"]}


def validate_graph(
    graph: KeypointGraph, x: dict[str, torch.Tensor], val: dict[str, np.ndarray], size: int
) -> dict:
    graph.eval()
    with torch.no_grad():
        o = graph(x["xy_norm"], x["conf"], x["class_prob"])
    xy = denormalise_xy(o["xy_norm"], size).numpy()
    rep = pck_report(xy, val["keypoints"], val["visibility"], val["box_side"])
    pred_vis = o["vis_logits"].argmax(-1).numpy()
    rep["visibility_accuracy"] = float((pred_vis == val["visibility"]).mean())
    return rep


# ---------------------------------------------------------------------------- driver


def train(
    cfg: TrainConfig,
    resume: bool = False,
    progress: bool = True,
    on_epoch: Callable[[str, int, dict], None] | None = None,
    train_crops: Sequence[LabeledCrop] | None = None,
    val_crops: Sequence[LabeledCrop] | None = None,
) -> dict:
    """Run both stages; returns the summary written to ``OUT/summary.json``.

    ``train_crops`` / ``val_crops`` replace ``cfg.data`` / ``cfg.val_data`` when given.
    """
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    hc = cfg.hourglass
    size, stride = hc.input_size, hc.stem_stride
    t0 = time.perf_counter()
    if train_crops is None:
        train_crops = load_sources(cfg.data, out / "cache", cfg.sim_size)
    if val_crops is None:
        val_crops = load_sources(cfg.val_data, out / "cache", cfg.sim_size)
    t_data = time.perf_counter() - t0
    log.info("data: %d train, %d val crops (%.0f s)", len(train_crops), len(val_crops), t_data)
    val = stack_examples(val_crops, size)

    model = KeypointHourglass(hc)
    init = torch.load(Path(cfg.init), weights_only=False) if cfg.init else None
    if init is not None:
        if HourglassConfig(**init["hourglass_config"]) != hc:
            raise ModelError(f"init {cfg.init}: hourglass {init['hourglass_config']} is not "
                             f"the configured {hc.to_dict()}")
        model.load_state_dict(init["hourglass"])
        log.info("hourglass starts from %s", cfg.init)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = math.ceil(len(train_crops) / cfg.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=cfg.lr, total_steps=cfg.epochs * steps_per_epoch, pct_start=0.15
    )
    start_epoch, history = 0, []
    ckpt_path = out / "checkpoint.pt"
    if resume and ckpt_path.is_file():
        ck = torch.load(ckpt_path, weights_only=False)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        start_epoch, history = ck["epoch"], ck["history"]
        if ck["sched"].get("total_steps") == cfg.epochs * steps_per_epoch:
            sched.load_state_dict(ck["sched"])
        else:  # epochs changed: a fresh one-cycle schedule over the remaining epochs
            log.warning("epoch count changed since the checkpoint; new LR schedule")
            sched = torch.optim.lr_scheduler.OneCycleLR(
                opt,
                max_lr=cfg.lr,
                pct_start=0.15,
                total_steps=max(cfg.epochs - start_epoch, 1) * steps_per_epoch,
            )
        log.info("resumed from %s at epoch %d", ckpt_path, start_epoch)

    t1 = time.perf_counter()
    aug = Augment()
    for epoch in range(start_epoch, cfg.epochs):
        model.train()
        rng = np.random.default_rng(cfg.seed * 1000 + epoch)
        order = rng.permutation(len(train_crops))
        bar = tqdm(
            range(steps_per_epoch), desc=f"hourglass {epoch + 1}/{cfg.epochs}", disable=not progress
        )
        run = {}
        for step in bar:
            idx = order[step * cfg.batch : (step + 1) * cfg.batch]
            t = to_tensors(stack_examples((train_crops[i] for i in idx), size, rng, aug), stride)
            o = model(t["image"])
            loss, parts = hourglass_loss(o, t, stride)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            run = {k: 0.9 * run.get(k, v) + 0.1 * v for k, v in parts.items()}
            if step % 20 == 0:
                bar.set_postfix({k: f"{v:.3f}" for k, v in run.items()})
        rep = validate_hourglass(model, val)
        history.append(
            {
                "stage": "hourglass",
                "epoch": epoch + 1,
                "loss": run,
                "val": _short(rep),
                "minutes": (time.perf_counter() - t1) / 60,
            }
        )
        log.info("hourglass epoch %d: %s", epoch + 1, history[-1]["val"])
        if on_epoch:
            on_epoch("hourglass", epoch + 1, rep)
        torch.save(
            {
                "model": model.state_dict(),
                "opt": opt.state_dict(),
                "sched": sched.state_dict(),
                "epoch": epoch + 1,
                "history": history,
                "hourglass": hc.to_dict(),
            },
            ckpt_path,
        )
        if cfg.max_minutes is not None and (time.perf_counter() - t1) / 60 > cfg.max_minutes:
            log.warning(
                "stopping stage 1 after epoch %d: time budget %.0f min", epoch + 1, cfg.max_minutes
            )
            break
    t_hg = time.perf_counter() - t1
    hg_val = validate_hourglass(model, val)

    # ---- stage 2: graph network on frozen hourglass outputs
    t2 = time.perf_counter()
    feats, targets_xy, targets_vis = [], [], []
    for p in range(cfg.gnn_passes):
        rng = np.random.default_rng(10_000 + p)
        # pass 0 sees the crops as validation does, later passes augmented like stage 1
        ex = stack_examples(train_crops, size, rng, aug if p > 0 else Augment.none())
        hg = run_hourglass(model, ex["image"])
        feats.append(gnn_inputs(hg, size))
        targets_xy.append(normalise_xy(torch.from_numpy(ex["keypoints"]), size))
        targets_vis.append(torch.from_numpy(ex["visibility"].astype(np.int64)))
    x_all = {k: torch.cat([f[k] for f in feats]) for k in feats[0]}
    xy_t, vis_t = torch.cat(targets_xy), torch.cat(targets_vis)
    x_val = gnn_inputs(run_hourglass(model, val["image"]), size)

    graph = KeypointGraph(cfg.graph)
    if init is not None:
        graph.load_state_dict(init["graph"])
    gopt = torch.optim.AdamW(graph.parameters(), lr=cfg.gnn_lr, weight_decay=1e-4)
    gbatch = 256
    gsteps = math.ceil(len(vis_t) / gbatch)
    gsched = torch.optim.lr_scheduler.OneCycleLR(
        gopt, max_lr=cfg.gnn_lr, total_steps=cfg.gnn_epochs * gsteps
    )
    gen = torch.Generator().manual_seed(cfg.seed)
    for epoch in range(cfg.gnn_epochs):
        graph.train()
        perm = torch.randperm(len(vis_t), generator=gen)
        run = {}
        for s in range(gsteps):
            idx = perm[s * gbatch : (s + 1) * gbatch]
            xb = corrupt({k: v[idx] for k, v in x_all.items()}, gen)
            o = graph(xb["xy_norm"], xb["conf"], xb["class_prob"])
            loss, parts = gnn_loss(o, xy_t[idx], vis_t[idx])
            gopt.zero_grad()
            loss.backward()
            gopt.step()
            gsched.step()
            run = {k: 0.9 * run.get(k, v) + 0.1 * v for k, v in parts.items()}
        if (epoch + 1) % 5 == 0 or epoch + 1 == cfg.gnn_epochs:
            rep = validate_graph(graph, x_val, val, size)
            history.append({"stage": "graph", "epoch": epoch + 1, "loss": run, "val": _short(rep)})
            log.info("graph epoch %d: %s", epoch + 1, history[-1]["val"])
            if on_epoch:
                on_epoch("graph", epoch + 1, rep)
    t_gnn = time.perf_counter() - t2
    gnn_val = validate_graph(graph, x_val, val, size)

    summary = {
        "train_crops": len(train_crops),
        "val_crops": len(val_crops),
        "epochs": cfg.epochs,
        "gnn_epochs": cfg.gnn_epochs,
        "minutes": {"data": t_data / 60, "hourglass": t_hg / 60, "graph": t_gnn / 60},
        "val_hourglass": hg_val,
        "val_graph": gnn_val,
        "history": history,
    }
    torch.save(
        {
            "hourglass": model.state_dict(),
            "graph": graph.state_dict(),
            "hourglass_config": hc.to_dict(),
            "graph_config": cfg.graph.to_dict(),
            "summary": summary,
        },
        out / "model.pt",
    )
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    return summary


def _short(rep: dict) -> dict:
    keep = {k: rep[k]["0.1"] for k in ("visible", "occluded") if k in rep}
    for k in ("class_accuracy", "visibility_accuracy"):
        if k in rep:
            keep[k] = rep[k]
    return keep


def load_trained(path: str | Path) -> tuple[KeypointHourglass, KeypointGraph, dict]:
    """Rebuild both networks from ``OUT/model.pt``; returns (hourglass, graph, summary)."""
    ck = torch.load(Path(path), weights_only=False)
    hg = KeypointHourglass(HourglassConfig(**ck["hourglass_config"]))
    hg.load_state_dict(ck["hourglass"])
    graph = KeypointGraph(GraphConfig(**ck["graph_config"]))
    graph.load_state_dict(ck["graph"])
    return hg.eval(), graph.eval(), ck.get("summary", {})


__all__ = ["TrainConfig", "load_trained", "train"]
