"""Export the reference model into the two ONNX graphs of ``matrack_rt.graph_io``."""

from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path

import onnx
import torch
from torch import nn

from .. import __version__
from ..graph_io import (
    FORMAT_VERSION, GRAPH1_INPUTS, GRAPH1_OUTPUTS, GRAPH2_INPUTS, GRAPH2_OUTPUTS, INPUT_FORMAT,
    ROLE_BACKBONE, ROLE_NTC, ntc_path_for,
)
from ..weights import WEIGHTS
from .matrack import Graph1View, Graph2View, MATrack

DEFAULT_OPSET = 17  # portable: opset 23+ emits the Attention op unknown to older runtimes / TensorRT


def model_id(model: MATrack) -> str:
    """Content hash of config + weights: both graphs of one export carry it."""
    h = hashlib.sha256(json.dumps(model.config.to_dict(), sort_keys=True).encode())
    for key, value in sorted(model.state_dict().items()):
        h.update(key.encode())
        h.update(value.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def metadata_for(model: MATrack, role: str, mid: str, precision: str = "fp32") -> dict[str, str]:
    c = model.config
    return {
        "matrack_rt.format": FORMAT_VERSION,
        "matrack_rt.role": role,
        "matrack_rt.model_id": mid,
        "matrack_rt.config_name": c.name,
        "matrack_rt.config": json.dumps(c.to_dict(), sort_keys=True),
        "matrack_rt.search_size": str(c.search_size),
        "matrack_rt.template_size": str(c.template_size),
        "matrack_rt.search_factor": repr(float(c.search_factor)),
        "matrack_rt.template_factor": repr(float(c.template_factor)),
        "matrack_rt.search_min_side": str(c.search_min_side),
        "matrack_rt.template_min_side": str(c.template_min_side),
        "matrack_rt.output_stride": str(c.output_stride),
        "matrack_rt.feat_size": str(c.feat_size),
        "matrack_rt.input_format": INPUT_FORMAT,
        "matrack_rt.normalization": json.dumps({"in_graph": True, "mean": c.mean, "std": c.std}),
        "matrack_rt.update_low": repr(float(c.update_low)),
        "matrack_rt.update_high": repr(float(c.update_high)),
        "matrack_rt.exporter_version": f"matrack-rt {__version__}, torch {torch.__version__}",
        "matrack_rt.precision": precision,
        "matrack_rt.stem": stem_description(c.stem),
    }


def stem_description(stem: str) -> str:
    """What the graph's stem is, in words (the model card and ``matrack-rt info`` show it)."""
    if stem == "patch":
        return "patch: O-ViT overlapped patch conv (16x16, stride 8)"
    spec = WEIGHTS[stem]
    return f"{stem}: {spec.description}, stride-8 stage + 2x2 conv; init from {spec.filename} (sha256 {spec.sha256[:16]})"


def set_metadata(proto: onnx.ModelProto, meta: dict[str, str]) -> None:
    keep = [p for p in proto.metadata_props if p.key not in meta]
    del proto.metadata_props[:]
    proto.metadata_props.extend(keep)
    for k, v in meta.items():
        proto.metadata_props.add(key=k, value=v)


BATCHES = ("1", "dynamic")


def _export(module: nn.Module, args: tuple, path: Path, inputs, outputs, opset: int, batch: str = "1") -> None:
    # batch "dynamic": axis 0 of every input and output is symbolic ("batch"), for MultiTracker's one call per frame
    axes = {name: {0: "batch"} for name in (*inputs, *outputs)} if batch == "dynamic" else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TorchScript exporter's deprecation chatter
        torch.onnx.export(
            module, args, str(path), input_names=list(inputs), output_names=list(outputs),
            opset_version=opset, do_constant_folding=True, dynamo=False, dynamic_axes=axes,
        )


def export_graphs(model: MATrack, out_path: str | Path, opset: int = DEFAULT_OPSET,
                  batch: str = "1") -> tuple[Path, Path]:
    """Write graph 1 to ``out_path`` and graph 2 beside it (``ntc_path_for``); fixed shapes, batch 1 or (``batch =
    "dynamic"``) a symbolic batch axis, which the metadata key ``matrack_rt.batch`` records.

    Returns both paths. The model is put in eval mode first: with Gumbel noise or batch statistics
    in the graph the export would be neither deterministic nor correct.
    """
    if not 17 <= opset <= 20:
        raise ValueError(f"opset must be in the portable range 17..20, got {opset}")
    if batch not in BATCHES:
        raise ValueError(f"batch must be one of {BATCHES}, got {batch!r}")
    model = model.eval()
    g1_path = Path(out_path)
    g2_path = Path(ntc_path_for(str(g1_path)))
    g1_path.parent.mkdir(parents=True, exist_ok=True)
    mid = model_id(model)
    from .matrack import count_graph_flops

    g1_flops, g2_flops = count_graph_flops(model)
    flops = {  # for `matrack-rt info` and the docs: both graphs (an upper bound per frame), and each
        "matrack_rt.gflops": f"{(g1_flops + g2_flops) / 1e9:.3f}",
        # graph 1 runs every frame, graph 2 at init and at most every min_update_interval frames
        "matrack_rt.gflops_graph1": f"{g1_flops / 1e9:.3f}",
        "matrack_rt.gflops_graph2": f"{g2_flops / 1e9:.3f}",
    }
    ins = model.example_inputs(generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        out = model(**ins)
    feeds = {**ins, **out}
    args1 = tuple(feeds[k] for k in GRAPH1_INPUTS)
    args2 = tuple(feeds[k] for k in GRAPH2_INPUTS)
    for module, args, path, names_in, names_out, role in (
        # Wrappers in eval too: the exporter restores each wrapper's mode recursively afterwards.
        (Graph1View(model).eval(), args1, g1_path, GRAPH1_INPUTS, GRAPH1_OUTPUTS, ROLE_BACKBONE),
        (Graph2View(model).eval(), args2, g2_path, GRAPH2_INPUTS, GRAPH2_OUTPUTS, ROLE_NTC),
    ):
        tmp = path.with_name(path.name + ".tmp")
        _export(module, args, tmp, names_in, names_out, opset, batch)
        proto = onnx.load(str(tmp))
        # files with a fixed batch carry no key (the runtime reads its absence as "1"), so they stay as they were
        batch_key = {"matrack_rt.batch": batch} if batch != "1" else {}
        set_metadata(proto, {**metadata_for(model, role, mid), **flops, **batch_key})
        onnx.checker.check_model(proto, full_check=True)
        onnx.save(proto, str(tmp))
        tmp.replace(path)
    return g1_path, g2_path
