#!/usr/bin/env python
"""Precision variants of an exported model pair (DESIGN.md section 5).

    python export/quantize.py MODEL.onnx [--int8-dynamic [--static-convs head] [--fp32-gates]] [--int8-hybrid] [--int8-static] [--fp16]
                              [--calib-frames N] [--calib-dataset otb --calib-root DIR] [--static-ops MatMul,Conv]

Writes beside MODEL.onnx, each with the same model id and sharing MODEL.ntc.onnx (graph 2 stays fp32):
- ``<stem>.int8.onnx``: dynamic int8 MatMuls, QInt8 weights, after ``quant_pre_process`` (QUInt8
  measured slower here); with ``--static-convs head`` the head's convolutions also run static int8
  (QLinearConv, calibrated as for ``.int8s``; a dynamic ConvInteger head measured slower); with
  ``--fp32-gates`` the AKTG's small MatMuls (its local, gate and classifier MLPs, 18 of graph 1's 33
  weight MatMuls with 64-wide inputs) stay fp32 and only the block and MHB projections go int8
  (the shipped file quantizes every MatMul);
- ``<stem>.int8h.onnx``: hybrid int8: the MatMuls dynamic as in ``.int8``, and the stem's
  convolutions (``/patch_embed/``) static int8 (QLinearConv: uint8 activations, per-channel int8
  weights), their activation ranges calibrated as for ``.int8s``; the head's convolutions stay fp32;
- ``<stem>.int8s.onnx``: static QDQ int8 (``--static-ops``, default MatMul and Conv), calibrated on
  the crops the fp32 tracker makes while following real sequences (``--calib-dataset/--calib-root``,
  e.g. the training split) or, without them, synthetic night sequences;
- ``<stem>.fp16.onnx``: fp16 weights via ``onnxruntime.transformers.float16`` with fp32/uint8 I/O
  (on a CPU this halves the file, not the time).
The NTC graph is tiny and stays fp32 in every variant.

    python export/quantize.py MODEL.onnx --fidelity VARIANT.onnx [VARIANT.onnx ...] [--calib-frames N]
                              [--calib-dataset otb --calib-root DIR] [--fidelity-seed S] [--json out.json]

compares variants with the fp32 graph crop by crop instead of writing one: every variant runs graph 1 on
the same recorded crops (``calibration_crops``) and its decoded box is compared with fp32's
(``crop_fidelity``). Why: a variant's AUC drift on a few sequences is chaotic (one changed peak sends a
whole sequence elsewhere; OpenVINO f32, exact to 1e-6, drifted +1.4 on dev/), while how often the
peak moves on fixed crops is a steady read of the quantization error, fit to choose a recipe on the
training split before any report set is tracked.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import onnx


def _meta(path: Path) -> dict[str, str]:
    return {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}


def _finish(src_meta: dict[str, str], out: Path, precision: str) -> Path:
    """The variant keeps the fp32 graph's metadata (its model id too) and shares its NTC file: the loaders
    find ``X.ntc.onnx`` for ``X.int8.onnx`` (``matrack_rt.graph_io.find_ntc_path``), so no copy is written."""
    proto = onnx.load(str(out))
    del proto.metadata_props[:]
    for k, v in {**src_meta, "matrack_rt.precision": precision}.items():
        proto.metadata_props.add(key=k, value=v)
    onnx.save(proto, str(out))
    return out


def calibration_crops(model_path: Path, frames: int, seed: int = 0, dataset: str | None = None,
                      root: str | None = None) -> list[dict[str, np.ndarray]]:
    """Graph-1 feeds recorded while the fp32 model tracks real sequences of ``dataset`` at ``root``
    (half of them darkened by the low-light model, as the tracker meets them at night), or, without
    a dataset, synthetic night sequences (eval seeds far from the benchmark's)."""
    from matrack_rt import OnnxModel, Tracker
    from matrack_rt.synth import EVAL_SEED_BASE, SceneConfig, make_sequence

    base = OnnxModel(model_path, providers=["CPUExecutionProvider"])
    feeds: list[dict[str, np.ndarray]] = []

    class Recorder:
        metadata = base.metadata

        def run_graph1(self, tokens, x):
            feeds.append({"template_tokens": tokens.copy(), "search": x.copy()})
            return base.run_graph1(tokens, x)

        def run_ntc(self, st, dt, zs, zd):
            return base.run_ntc(st, dt, zs, zd)


    if dataset:
        import cv2

        from matrack_rt.eval.datasets import load_dataset
        from matrack_rt.lowlight import apply_low_light, sample_low_light

        rng = np.random.default_rng(seed)
        seqs = load_dataset(dataset, root)
        per_seq = max(2, frames // len(seqs) + 1)
        for k, s in enumerate(seqs):
            night = sample_low_light(rng) if k % 2 else None
            imgs = [cv2.imread(f) for f in s.frames[: per_seq + 1]]
            if night:
                imgs = [apply_low_light(im, night, rng) for im in imgs]
            t = Tracker(Recorder())
            t.init(imgs[0], s.ground_truth[0])
            for im in imgs[1:]:
                t.track(im)
        rng.shuffle(feeds)
        return feeds[:frames]
    k = 0
    while len(feeds) < frames:
        seq = make_sequence(EVAL_SEED_BASE + 900_000 + seed + k, 40, SceneConfig(backgrounds="procedural"))
        t = Tracker(Recorder())
        t.init(seq.frames[0], seq.boxes[0])
        for f in seq.frames[1:]:
            t.track(f)
        k += 1
    return feeds[:frames]


# A crop whose decoded box overlaps fp32's by less than this counts as a moved peak: the variant
# would send the tracker elsewhere on that frame.
MOVED_IOU = 0.5


def crop_fidelity(reference: list[dict[str, np.ndarray]], variant: list[dict[str, np.ndarray]],
                  window: np.ndarray | None) -> dict[str, float]:
    """How closely a variant's graph-1 outputs follow fp32's on the same crops, decoded as the tracker
    decodes them (``decode_peak`` with its window): mean and 5th-percentile IoU of the two boxes, the
    share of crops whose peak moved (IoU < ``MOVED_IOU``) and the mean absolute change of the peak score."""
    from matrack_rt.eval.metrics import overlap_ratio
    from matrack_rt.geometry import cxcywh_to_xywh, decode_peak

    if len(reference) != len(variant) or not reference:
        raise ValueError(f"need the same non-zero number of crops, got {len(reference)} and {len(variant)}")
    peaks = [[decode_peak(o["score_map"][0, 0], o["size_map"][0], o["offset_map"][0], window) for o in outs]
             for outs in (reference, variant)]
    # boxes in crop units may start left of or above the crop, which overlap_ratio reads as absent ground
    # truth (a coordinate <= 0, pysot's rule): both move one crop right and down, the IoU does not change
    ref_box, var_box = (np.array([cxcywh_to_xywh(box) + (1, 1, 0, 0) for box, _, _ in p]) for p in peaks)
    iou = np.maximum(overlap_ratio(var_box, ref_box), 0.0)  # an empty fp32 box: a miss, as in pseudo.py
    score_change = np.abs([a[1] - b[1] for a, b in zip(*peaks)])
    return {"crops": len(iou), "mean_iou": round(float(iou.mean()), 5),
            "p05_iou": round(float(np.quantile(iou, 0.05)), 5), "moved": round(float((iou < MOVED_IOU).mean()), 5),
            "mean_abs_score_change": round(float(score_change.mean()), 5)}


def fidelity(model: Path, variants: list[Path], frames: int, seed: int, dataset: str | None,
             root: str | None) -> dict[str, dict]:
    """``crop_fidelity`` of each variant on ``frames`` crops the fp32 tracker makes (``calibration_crops``
    with ``seed``: use another seed than the calibration's 0 for crops the static recipes never saw)."""
    from matrack_rt import OnnxModel
    from matrack_rt.geometry import hanning_window

    missing = [str(v) for v in variants if not v.is_file()]
    if missing:  # before the (slow) recording
        raise SystemExit(f"no such variant file(s): {', '.join(missing)}")
    feeds = calibration_crops(model, frames, seed=seed, dataset=dataset, root=root)
    ref = OnnxModel(model, providers=["CPUExecutionProvider"])
    window = hanning_window(ref.metadata.feat_size, ref.metadata.window_power)  # the window the tracker decodes with
    reference = [ref.run_graph1(f["template_tokens"], f["search"]) for f in feeds]
    out = {}
    for v in variants:
        m = OnnxModel(v, providers=["CPUExecutionProvider"])
        if m.metadata.model_id != ref.metadata.model_id:
            raise SystemExit(f"{v}: model id {m.metadata.model_id} is not {model}'s {ref.metadata.model_id}")
        out[str(v)] = crop_fidelity(reference, [m.run_graph1(f["template_tokens"], f["search"]) for f in feeds],
                                    window)
    return out


def _calibration_reader(feeds: list[dict[str, np.ndarray]]):
    """onnxruntime's calibration interface over recorded graph-1 feeds (static and hybrid int8)."""
    from onnxruntime.quantization import CalibrationDataReader

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.it = iter(feeds)

        def get_next(self):
            return next(self.it, None)

    return Reader()


# Convolutions a mixed variant may run in static int8, by the module they sit in.
CONV_SCOPES = {"stem": "/patch_embed/", "head": "/head/"}


def _static_convs(pre: Path, out: Path, scopes: tuple[str, ...], reader) -> None:
    """Quantize the convolutions under ``scopes`` to QLinearConv (uint8 activations calibrated by
    ``reader``, per-channel int8 weights); everything else stays as it is."""
    from onnxruntime.quantization import QuantFormat, QuantType, quantize_static

    nodes = onnx.load(str(pre)).graph.node
    names = [n.name for n in nodes if n.op_type == "Conv" and any(CONV_SCOPES[s] in n.name for s in scopes)]
    if not names:
        raise SystemExit(f"{pre}: no convolutions under {[CONV_SCOPES[s] for s in scopes]} to quantize")
    quantize_static(str(pre), str(out), reader, quant_format=QuantFormat.QOperator, op_types_to_quantize=["Conv"],
                    nodes_to_quantize=names, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                    per_channel=True)


# the AKTG's MatMuls by the modules they sit in (--fp32-gates keeps them fp32)
GATE_SCOPES = ("/aktg/", "/local/")


def _gate_matmuls(pre: Path) -> list[str]:
    """Names the dynamic quantizer gives the AKTG's MatMuls in ``pre`` (a Gemm that
    ``quant_pre_process`` fused from MatMul + Add is split back into ``<name>_MatMul`` + Add)."""
    return [n.name + ("_MatMul" if n.op_type == "Gemm" else "") for n in onnx.load(str(pre)).graph.node
            if n.op_type in ("MatMul", "Gemm") and any(s in n.name for s in GATE_SCOPES)]


def _int8_matmuls(model: Path, out: Path, per_channel: bool, static_convs: tuple[str, ...], calib_frames: int,
                  dataset: str | None, root: str | None, fp32_gates: bool = False) -> None:
    from onnxruntime.quantization import QuantType, quantize_dynamic
    from onnxruntime.quantization.shape_inference import quant_pre_process

    unknown = [s for s in static_convs if s not in CONV_SCOPES]
    if unknown:  # before the (slow) calibration and before any file is written
        raise SystemExit(f"unknown convolution scope(s) {unknown}; expected some of {sorted(CONV_SCOPES)}")
    with tempfile.TemporaryDirectory() as tmp:
        pre, convs = Path(tmp) / "pre.onnx", Path(tmp) / "convs.onnx"
        quant_pre_process(str(model), str(pre))
        if static_convs:
            reader = _calibration_reader(calibration_crops(model, calib_frames, dataset=dataset, root=root))
            _static_convs(pre, convs, static_convs, reader)
            pre = convs
        skip = _gate_matmuls(pre) if fp32_gates else []
        if fp32_gates and not skip:
            raise SystemExit(f"{model}: no AKTG MatMuls (under {GATE_SCOPES}) to keep in fp32")
        # per-channel weights fill each column's int8 range, so on x86 CPUs without VNNI/AMX (AVX2's u8s8 pair
        # sums are 16-bit) they saturate: measured on an AVX2 EPYC, mean IoU to fp32 0.981 against 0.994
        # per-tensor, and a test model's maps off by 0.09 (bound 0.05). 7-bit weights (onnxruntime's reduce_range, which its docs advise
        # for per-channel on non-VNNI machines) cannot saturate there, so the file behaves alike on every CPU.
        quantize_dynamic(str(pre), str(out), op_types_to_quantize=["MatMul"], weight_type=QuantType.QInt8,
                         per_channel=per_channel, reduce_range=per_channel, nodes_to_exclude=skip)


def int8_dynamic(model: Path, per_channel: bool = False, static_convs: tuple[str, ...] = (), calib_frames: int = 200,
                 dataset: str | None = None, root: str | None = None, fp32_gates: bool = False) -> Path:
    """``.int8``: MatMul weights to int8 (one scale per tensor, or per output column with
    ``per_channel``), activations quantized on the fly. Convolutions stay fp32, except those under
    ``static_convs`` (``CONV_SCOPES``), which run static int8 with activation ranges calibrated on
    real crops (``calibration_crops``). Why the head: once the MatMuls are int8, its first 3x3 conv
    (192 -> 288 channels) is graph 1's largest node, and QLinearConv runs it in integer arithmetic
    where a dynamic scheme cannot (ConvInteger re-quantizes every activation; measured slower).
    Measured on an earlier model: graph 1 12-14% faster, but 2.5 AUC points below fp32 on dev/, so the
    shipped ``.int8`` is the plain dynamic recipe. ``fp32_gates``: the AKTG's MatMuls stay fp32
    (measured on an earlier 3-block model: AUC drift from fp32 -0.0 on dev/ and -0.8 on the synthetic
    set against +0.2 and -1.3 with every MatMul in int8, end-to-end speed equal within noise)."""
    out = model.with_name(model.stem + ".int8.onnx")
    _int8_matmuls(model, out, per_channel, static_convs, calib_frames, dataset, root, fp32_gates)
    precision = "int8-dynamic-per-channel" if per_channel else "int8-dynamic"
    if static_convs:
        precision += "+static-" + "-".join(static_convs)
    if fp32_gates:
        precision += "+fp32-gates"
    return _finish(_meta(model), out, precision)


def int8_hybrid(model: Path, calib_frames: int, dataset: str | None = None, root: str | None = None) -> Path:
    """``.int8h``: the MatMuls dynamic as in ``.int8``, and the stem's convolutions static int8.
    Measured on an earlier model: no faster end to end and 1-7 AUC points below fp32; kept to compare."""
    out = model.with_name(model.stem + ".int8h.onnx")
    _int8_matmuls(model, out, False, ("stem",), calib_frames, dataset, root)
    return _finish(_meta(model), out, "int8-hybrid")


def int8_static(model: Path, calib_frames: int, ops: tuple[str, ...] = ("MatMul", "Conv"),
                dataset: str | None = None, root: str | None = None) -> Path:
    from onnxruntime.quantization import QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    reader = _calibration_reader(calibration_crops(model, calib_frames, dataset=dataset, root=root))
    out = model.with_name(model.stem + ".int8s.onnx")
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(model), str(pre))
        quantize_static(str(pre), str(out), reader, quant_format=QuantFormat.QDQ, op_types_to_quantize=list(ops),
                        activation_type=QuantType.QInt8, weight_type=QuantType.QInt8, per_channel=True)
    return _finish(_meta(model), out, "int8-static-qdq")


def fp16(model: Path) -> Path:
    from onnxruntime.transformers.float16 import convert_float_to_float16

    out = model.with_name(model.stem + ".fp16.onnx")
    proto = convert_float_to_float16(onnx.load(str(model)), keep_io_types=True)
    onnx.save(proto, str(out))
    return _finish(_meta(model), out, "fp16")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", type=Path, help="graph 1 (fp32) of an exported pair")
    ap.add_argument("--int8-dynamic", action="store_true")
    ap.add_argument("--per-channel", action="store_true", help="int8 dynamic: one weight scale per output column")
    ap.add_argument("--static-convs", default="", help="int8 dynamic: also run these convolutions in static int8 "
                    f"(comma-separated, of {','.join(CONV_SCOPES)}; calibrated as --int8-static)")
    ap.add_argument("--fp32-gates", action="store_true", help="int8 dynamic: keep the AKTG's small MatMuls in fp32")
    ap.add_argument("--int8-hybrid", action="store_true", help="int8 MatMuls (dynamic) and stem convolutions (static)")
    ap.add_argument("--int8-static", action="store_true")
    ap.add_argument("--fp16", action="store_true")
    ap.add_argument("--calib-frames", type=int, default=200)
    ap.add_argument("--calib-dataset", help="calibrate static int8 on this dataset's sequences (e.g. otb)")
    ap.add_argument("--calib-root", help="root of --calib-dataset (e.g. ../shared/data/real/train)")
    ap.add_argument("--static-ops", default="MatMul,Conv", help="op types static int8 quantizes")
    ap.add_argument("--fidelity", nargs="+", type=Path, metavar="VARIANT",
                    help="write nothing: compare these variants of MODEL with it crop by crop")
    ap.add_argument("--fidelity-seed", type=int, default=1, help="--fidelity: seed of the recorded crops")
    ap.add_argument("--json", type=Path, help="--fidelity: also write the figures here")
    args = ap.parse_args(argv)
    if args.fidelity:
        res = fidelity(args.model, args.fidelity, args.calib_frames, args.fidelity_seed, args.calib_dataset,
                       args.calib_root)
        for v, r in res.items():
            print(f"{v}: mean IoU {r['mean_iou']:.4f}, 5th pct {r['p05_iou']:.4f}, moved {100 * r['moved']:.2f}% "
                  f"of {r['crops']} crops, score change {r['mean_abs_score_change']:.4f}")
        if args.json:
            command = "python export/quantize.py " + " ".join(sys.argv[1:] if argv is None else argv)
            args.json.write_text(json.dumps({"reference": str(args.model), "command": command, "variants": res},
                                            indent=2) + "\n")
        return 0
    static_convs = tuple(s for s in args.static_convs.split(",") if s)  # checked before anything is written
    variants = {
        "int8_dynamic": lambda: int8_dynamic(args.model, args.per_channel, static_convs, args.calib_frames,
                                             args.calib_dataset, args.calib_root, args.fp32_gates),
        "int8_hybrid": lambda: int8_hybrid(args.model, args.calib_frames, args.calib_dataset, args.calib_root),
        "int8_static": lambda: int8_static(args.model, args.calib_frames, tuple(args.static_ops.split(",")),
                                           args.calib_dataset, args.calib_root),
        "fp16": lambda: fp16(args.model),
    }
    for name in [v for v in variants if getattr(args, v)] or list(variants):
        out = variants[name]()
        print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
