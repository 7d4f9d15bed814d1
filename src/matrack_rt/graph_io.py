"""Names shared by the torch model, the exporter and the runtime: the contract of the two graphs.

Graph 1 (backbone + head), run on every frame: the template tokens (float32 (1, N_t, C), what graph 2
made of the two templates) and the search crop (uint8 (1, S, S, 3) BGR) in; the score / size / offset
maps and the two token sets the NTC needs out. The runtime decodes the maps itself because the Hanning
window is applied to the score map before the peak is taken (and can be switched off).
Graph 2 (NTC, the template side), run at init and when an update is possible: graph 1's token
outputs and the two template crops (uint8 (1, T, T, 3) BGR: the static one and the candidate dynamic
one) in; the confidence s_c in (0, 1) and the template tokens of that pair out. The template tokens
do not depend on the search frame (stem + MHB template fusion, paper eq. 1-2), so the runtime keeps
them and graph 1 never recomputes them (12% of graph 1's time on the edge model).
At init there are no tokens yet: the runtime feeds zeros and reads only ``template_tokens``.
For a model with ``template_attention = "self"`` the template tokens are graph 2's cache of the whole
template stream (``MATrackConfig.template_token_rows`` rows); the contract is the same.
"""

import os
from pathlib import Path

GRAPH1_INPUTS = ("template_tokens", "search")
GRAPH1_OUTPUTS = ("score_map", "size_map", "offset_map", "search_tokens", "dynamic_tokens")
GRAPH2_INPUTS = ("search_tokens", "dynamic_tokens", "template_static", "template_dynamic")
GRAPH2_OUTPUTS = ("confidence", "template_tokens")

ROLE_BACKBONE = "backbone_head"
ROLE_NTC = "ntc"

# metadata_props written by the exporter and required by the runtime.
META_KEYS = (
    "matrack_rt.format",  # version of this contract
    "matrack_rt.role",
    "matrack_rt.model_id",
    "matrack_rt.config_name",
    "matrack_rt.config",  # the full config as JSON
    "matrack_rt.search_size",
    "matrack_rt.template_size",
    "matrack_rt.search_factor",
    "matrack_rt.template_factor",
    "matrack_rt.output_stride",
    "matrack_rt.feat_size",
    "matrack_rt.input_format",
    "matrack_rt.normalization",
    "matrack_rt.update_low",
    "matrack_rt.update_high",
    "matrack_rt.exporter_version",
    "matrack_rt.precision",
)
FORMAT_VERSION = "2"  # 1: graph 1 took the three crops (no template caching)
INPUT_FORMAT = "uint8 NHWC BGR 0..255"


# graph-1 variants beside the fp32 graph X.onnx, as export/quantize.py names them (X.int8.onnx, ...)
VARIANT_SUFFIXES = (".int8", ".int8h", ".int8s", ".fp16")


def ntc_path_for(graph1_path: str) -> str:
    """Where graph 2 of graph 1 is written: ``name.onnx`` -> ``name.ntc.onnx``."""
    if graph1_path.endswith(".onnx"):
        return graph1_path[: -len(".onnx")] + ".ntc.onnx"
    return graph1_path + ".ntc.onnx"


def fp32_graph_of(graph1_path: str | os.PathLike) -> Path:
    """The fp32 graph of a variant file: ``X.int8.onnx`` -> ``X.onnx`` (an fp32 path is returned as is)."""
    p = Path(graph1_path)
    for suffix in VARIANT_SUFFIXES:
        if p.name.endswith(suffix + ".onnx"):
            return p.with_name(p.name[: -len(suffix + ".onnx")] + ".onnx")
    return p


def find_ntc_path(graph1_path: str | os.PathLike) -> Path:
    """Graph 2 of graph 1 as loaders look for it: ``name.ntc.onnx`` beside it, else the fp32 graph's.

    A quantized variant changes graph 1 only (graph 2 runs every 10th frame at most and stays fp32), so
    ``X.int8.onnx`` shares ``X.ntc.onnx`` with ``X.onnx`` rather than shipping a second copy of the same
    bytes. When neither exists, the path beside graph 1 is returned, for the caller's error message."""
    own = Path(ntc_path_for(str(graph1_path)))
    shared = Path(ntc_path_for(str(fp32_graph_of(graph1_path))))
    return own if own.is_file() or not shared.is_file() else shared
