"""Names shared by the torch model, the exporter and the runtime: the contract of the two graphs.

Graph 1 (backbone + head): three uint8 crops (1, H, W, 3) BGR in; the score / size / offset maps and
the two token sets the NTC needs out. The runtime decodes the maps itself because the Hanning window
is applied to the score map before the peak is taken (and can be switched off).
Graph 2 (NTC): graph 1's token outputs in, under the same names; the confidence s_c in (0, 1) out.
"""

GRAPH1_INPUTS = ("template_static", "template_dynamic", "search")
GRAPH1_OUTPUTS = ("score_map", "size_map", "offset_map", "search_tokens", "dynamic_tokens")
GRAPH2_INPUTS = ("search_tokens", "dynamic_tokens")
GRAPH2_OUTPUTS = ("confidence",)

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
FORMAT_VERSION = "1"
INPUT_FORMAT = "uint8 NHWC BGR 0..255"


def ntc_path_for(graph1_path: str) -> str:
    """Where graph 2 lies beside graph 1: ``name.onnx`` -> ``name.ntc.onnx``."""
    if graph1_path.endswith(".onnx"):
        return graph1_path[: -len(".onnx")] + ".ntc.onnx"
    return graph1_path + ".ntc.onnx"
