"""A trainable checkpoint from an exported keypoint model (torch; training only).

The shipped ``keypoints.onnx`` is all that is kept of a training run, so a later round
that wants to fine-tune it (new data, the same architecture) rebuilds the torch networks
from the ONNX file's weights:

1. a fresh :class:`~keypoints.export.KeypointModel` of the same configuration is exported
   with every batch norm set to a pure shift (mean 0, variance 1, scale √(1+ε)), so the
   exporter's folding leaves each convolution's weight unchanged and turns the shift into
   the convolution's bias. Matching that export's initializers against the fresh torch
   tensors (by name, or by exact value, transposed for the graph network's matrix
   products) tells which ONNX initializer is which torch parameter;
2. the shipped file must have the same graph (initializer names and shapes): its values
   are loaded through that mapping — folded convolution weights as weights, folded biases
   as batch-norm shifts;
3. each batch norm's running statistics are then set to those of its convolution's output
   on real crops, with scale and shift chosen so the network computes exactly the same
   function in eval mode (``(z − μ)/√(σ²+ε)·√(σ²+ε) + b + μ = z + b``). Fine-tuning in
   train mode then normalises by batch statistics close to the stored ones, as the
   original training did, instead of by a unit variance the folded weights never had.

The result is checked against onnxruntime on the same crops (:func:`keypoints.export.parity`).
"""

from __future__ import annotations

import itertools
import logging
import tempfile
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper
from torch import nn

from keypoints.errors import ModelError
from keypoints.export import export_onnx
from keypoints.gnn import GraphConfig, KeypointGraph
from keypoints.hourglass import HourglassConfig, KeypointHourglass

log = logging.getLogger(__name__)

__all__ = ["import_onnx", "save_checkpoint"]


def _shift_only_bn(model: nn.Module, gen: torch.Generator) -> None:
    """Every BatchNorm2d becomes ``x + β`` (β random, so each one is recognisable)."""
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.zero_()
            m.running_var.fill_(1.0)
            m.weight.data.fill_(float(np.sqrt(1.0 + m.eps)))
            m.bias.data.copy_(torch.randn(m.num_features, generator=gen))


def _fresh(hc: HourglassConfig, gc: GraphConfig) -> tuple[KeypointHourglass, KeypointGraph]:
    gen = torch.Generator().manual_seed(12345)
    hg, graph = KeypointHourglass(hc), KeypointGraph(gc)
    with torch.no_grad():
        for p in list(hg.parameters()) + list(graph.parameters()):
            p.copy_(torch.randn(p.shape, generator=gen))  # no two tensors alike
        _shift_only_bn(hg, gen)
    return hg.eval(), graph.eval()


def _load(path: Path) -> onnx.ModelProto:
    try:
        return onnx.load(str(path))
    except Exception as exc:
        raise ModelError(f"{path}: not a readable ONNX model ({exc})") from exc


def _initializers(proto: onnx.ModelProto) -> dict[str, np.ndarray]:
    return {i.name: numpy_helper.to_array(i) for i in proto.graph.initializer}


def _torch_sources(hg: KeypointHourglass, graph: KeypointGraph
                   ) -> list[tuple[str, str, torch.Tensor]]:
    """(network, state-dict key, tensor) of every parameter an initializer can be."""
    out = []
    for net, module in (("hourglass", hg), ("graph", graph)):
        for key, t in module.state_dict().items():
            if key.endswith(("running_mean", "running_var", "num_batches_tracked")):
                continue
            out.append((net, key, t))
    return out


def _mapping(hc: HourglassConfig, gc: GraphConfig, flip_test: bool
             ) -> tuple[dict[str, tuple[str, str, bool]], dict[str, tuple[int, ...]]]:
    """ONNX initializer name -> (network, key, transposed), and the initializer shapes."""
    hg, graph = _fresh(hc, gc)
    with tempfile.TemporaryDirectory() as tmp:
        path = export_onnx(hg, graph, Path(tmp) / "fresh.onnx", flip_test=flip_test)
        inits = _initializers(_load(path))
    sources = _torch_sources(hg, graph)
    by_name = {f"{net}.{key}": (net, key) for net, key, _ in sources}
    mapping: dict[str, tuple[str, str, bool]] = {}
    for name, arr in inits.items():
        if name in by_name:
            mapping[name] = (*by_name[name], False)
            continue
        hits = []
        for net, key, t in sources:
            v = t.detach().numpy()
            # folding multiplies a weight by γ/√(σ²+ε), 1 up to rounding here
            if v.shape == arr.shape and np.allclose(v, arr, rtol=1e-5, atol=1e-7):
                hits.append((net, key, False))
            elif v.ndim == 2 and v.T.shape == arr.shape and np.allclose(v.T, arr, rtol=1e-5,
                                                                        atol=1e-7):
                hits.append((net, key, True))
        if len(hits) == 1:
            mapping[name] = hits[0]
        elif arr.dtype.kind == "f" and arr.size > 1:  # scalars, shapes: graph, not weights
            raise ModelError(f"initializer {name} {arr.shape}: {len(hits)} torch matches")
    covered = {(net, key) for net, key, _ in mapping.values()}
    # a batch norm's scale is folded into its convolution's weight
    covered |= {("hourglass", f"{bn}.weight") for bn in _bn_of_conv(hg).values()}
    missing = [f"{net}.{key}" for net, key, _ in sources if (net, key) not in covered]
    if missing:
        raise ModelError(f"no ONNX initializer for {missing[:5]} ({len(missing)} in all)")
    return mapping, {n: tuple(a.shape) for n, a in inits.items()}


def _bn_of_conv(hg: KeypointHourglass) -> dict[str, str]:
    """Conv key prefix -> the key prefix of the BatchNorm2d right after it."""
    out = {}
    for name, m in hg.named_modules():
        if isinstance(m, nn.Sequential):
            kids = list(m.named_children())
            for (a, ma), (b, mb) in itertools.pairwise(kids):
                if isinstance(ma, nn.Conv2d) and isinstance(mb, nn.BatchNorm2d):
                    prefix = f"{name}." if name else ""
                    out[f"{prefix}{a}"] = f"{prefix}{b}"
    return out


@torch.no_grad()
def _calibrate_bn(hg: KeypointHourglass, images: np.ndarray) -> None:
    """Set running statistics to the convolutions' output statistics on ``images``
    (N, S, S, 3 uint8 BGR) without changing the eval-mode function."""
    convs = _bn_of_conv(hg)
    modules = dict(hg.named_modules())
    stats: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
    hooks = []
    for conv_name in convs:
        def hook(_m: nn.Module, _inp: tuple, out: torch.Tensor, name: str = conv_name) -> None:
            stats[name] = (out.mean(dim=(0, 2, 3)), out.var(dim=(0, 2, 3), unbiased=False))
        hooks.append(modules[conv_name].register_forward_hook(hook))
    try:
        x = torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2), np.float32))
        hg.eval()(x)
    finally:
        for h in hooks:
            h.remove()
    for conv_name, bn_name in convs.items():
        bn = modules[bn_name]
        mean, var = stats[conv_name]
        var = var.clamp_min(1e-6)
        shift = bn.bias.detach().clone()  # the folded convolution bias
        bn.running_mean.copy_(mean)
        bn.running_var.copy_(var)
        bn.weight.copy_(torch.sqrt(var + bn.eps))
        bn.bias.copy_(shift + mean)


def import_onnx(
    path: str | Path,
    images: np.ndarray,
    hourglass: HourglassConfig | None = None,
    graph: GraphConfig | None = None,
) -> tuple[KeypointHourglass, KeypointGraph, bool]:
    """Torch networks computing what the ONNX keypoint model at ``path`` computes.

    Args:
        images: (N, S, S, 3) uint8 BGR crops for the batch-norm statistics (a few hundred
            training-like crops).
        hourglass, graph: the architecture (default: the shipped one's).

    Returns: (hourglass, graph, flip_test) in eval mode.

    Raises:
        ModelError: the file is not a keypoint model of this architecture.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"keypoint model {path} not found")
    hc, gc = hourglass or HourglassConfig(), graph or GraphConfig()
    proto = _load(path)
    meta = {p.key: p.value for p in proto.metadata_props}
    flip_test = meta.get("flip_test", "false") == "true"
    mapping, shapes = _mapping(hc, gc, flip_test)
    inits = _initializers(proto)
    if {n: tuple(a.shape) for n, a in inits.items()} != shapes:
        raise ModelError(f"{path}: its graph differs from a {hc} / {gc} export "
                         "(another architecture or exporter); cannot map its weights")
    hg, net = KeypointHourglass(hc), KeypointGraph(gc)
    with torch.no_grad():
        _shift_only_bn(hg, torch.Generator().manual_seed(0))
    # state_dict() tensors share the modules' storage: copying into them loads the weights
    # (every parameter has its initializer: _mapping checked it)
    states = {"hourglass": hg.state_dict(), "graph": net.state_dict()}
    for name, (which, key, transposed) in mapping.items():
        value = torch.from_numpy(np.array(inits[name].T if transposed else inits[name]))
        states[which][key].copy_(value)
    _calibrate_bn(hg, images)
    return hg.eval(), net.eval(), flip_test


def save_checkpoint(hg: KeypointHourglass, graph: KeypointGraph, out: str | Path,
                    source: str) -> Path:
    """Write ``out`` in the format :func:`keypoints.train.load_trained` reads."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"hourglass": hg.state_dict(), "graph": graph.state_dict(),
                "hourglass_config": hg.config.to_dict(),
                "graph_config": graph.config.to_dict(),
                "summary": {"imported_from": source}}, out)
    return out
