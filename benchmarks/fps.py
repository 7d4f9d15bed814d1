#!/usr/bin/env python
"""End-to-end FPS of the runtime, with the time broken down, and side-by-side references.

    python benchmarks/fps.py [--model M.onnx] [--video V --box x,y,w,h] [--frames 300]
                             [--threads default,1,2] [--spin on,off] [--variants fp32,int8,int8h,int8s,fp16] [--rounds 5]
                             [--providers CPUExecutionProvider] [--backends openvino,openvino-bf16,opencv]
                             [--baseline-model PREV.onnx] [--no-torch] [--peer-nanotrack DIR]
                             [--configs base,small,tiny,edge] [--drift-sequences K] [--json out.json]

Per model variant x execution provider x thread count: warm-up, then N tracked frames (real decoded
frames: the synthetic night clip, or your video), p50/p90/p99 latency and FPS end to end, split into
crop/preprocess, graph 1, NTC graph, decode/postprocess and the rest of the Python around the
sessions. Rows take turns (a fresh order each round, an untimed ``--settle-ms`` pause after each turn): every row tracks a share of its frames in each of ``--rounds`` rounds, so a
host that slows down mid-run slows every row alike, and ``*_by_round`` ratios compare frames timed
close together. In the same run: the torch reference model (eager, same frames, same tracker logic) and,
optionally, OpenCV's TrackerNano with the NanoTrack v2 files, so every ratio comes from one run.
``--configs`` adds a table of the named configurations (random weights: speed does not depend on
them) with GFLOPs and the fraction of this machine's measured fp32 MatMul peak each reaches; graph 1
in onnxruntime and the torch model take turns (``--config-rounds``), ``ort_vs_torch_by_round`` their ratio.
``--drift-sequences K`` adds the AUC of each precision variant on K held-out synthetic sequences.
``--threads default`` is what ``Tracker()`` picks by itself; ``--baseline-model`` runs another
model's variants in the same run; ``summary`` in the JSON names the best row, the default's share
of it and the ratio to NanoTrack.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

from matrack_rt import ModelFileError, OnnxModel, Tracker, default_model_path
from matrack_rt.config import CONFIGS
from matrack_rt.geometry import crop, crop_info, decode_peak
from matrack_rt.graph_io import find_ntc_path
from matrack_rt.loader import onnx_model
from matrack_rt.session import CPU_DISABLED_OPTIMIZERS, cpuinfo_field

# what OpenCV uses in this process before any engine pins it (OpenCVDnnBackend(threads=) sets it process-wide)
OPENCV_DEFAULT_THREADS = cv2.getNumThreads()

VARIANT_SUFFIX = {"fp32": "", "int8": ".int8", "int8h": ".int8h", "int8s": ".int8s", "fp16": ".fp16"}


# the CPU features int8 and bf16 speed (and int8 numerics) depend on: without VNNI/AMX dynamic int8 gained only
# 1.03-1.08x over fp32 on an AVX2 EPYC, where the AMX Xeon ran it at NanoTrack's speed
ISA_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_int8", "amx_bf16")


def machine() -> dict:
    flags = set((cpuinfo_field("flags") or "").split())
    return {"cpu": cpuinfo_field("model name") or platform.processor(), "cores": os.cpu_count(),
            "isa": [f for f in ISA_FLAGS if f in flags], "python": platform.python_version(),
            "onnxruntime": ort.__version__, "opencv": cv2.__version__, "numpy": np.__version__,
            "available_providers": ort.get_available_providers(), "platform": platform.platform()}


class TimedBackend:
    """Wraps a backend and records the wall time of every session call."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.metadata = inner.metadata
        self.g1: list[float] = []
        self.ntc: list[float] = []
        self.last_maps: dict | None = None  # graph 1's latest outputs (the decode is re-timed on them)

    def run_graph1(self, tokens, x):
        t = time.perf_counter()
        out = self.inner.run_graph1(tokens, x)
        self.g1.append(time.perf_counter() - t)
        self.last_maps = out
        return out

    def run_ntc(self, st, dt, zs, zd):
        t = time.perf_counter()
        out = self.inner.run_ntc(st, dt, zs, zd)
        self.ntc.append(time.perf_counter() - t)
        return out


def random_feeds(sess: ort.InferenceSession, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Fresh random inputs for any graph: uint8 crops, float32 tokens of unit scale."""
    feeds = {}
    for i in sess.get_inputs():
        shape = [int(d) for d in i.shape]
        feeds[i.name] = (rng.integers(0, 256, shape, dtype=np.uint8) if i.type == "tensor(uint8)"
                         else rng.standard_normal(shape).astype(np.float32))
    return feeds


def load_frames(args) -> tuple[list[np.ndarray], tuple[float, float, float, float], str]:
    if args.video:
        if not args.box:
            sys.exit("--video needs --box x,y,w,h (the target in its first frame)")
        cap = cv2.VideoCapture(args.video)
        frames = []
        while len(frames) < args.frames + args.warmup + 1:
            ok, f = cap.read()
            if not ok:
                break
            frames.append(f)
        if len(frames) < 2:
            sys.exit(f"cannot read frames from {args.video}")
        return frames, tuple(float(v) for v in args.box.split(",")), args.video
    from matrack_rt.synth import EVAL_SEED_BASE, SceneConfig, make_sequence

    seq = make_sequence(EVAL_SEED_BASE + 7, min(args.frames + args.warmup + 1, 400), SceneConfig(backgrounds="procedural"))
    return seq.frames, tuple(float(v) for v in seq.boxes[0]), f"synthetic night clip {seq.name} (480x360)"


def percentiles(xs: list[float]) -> dict:
    a = np.asarray(xs) * 1000
    return {"p50_ms": float(np.percentile(a, 50)), "p90_ms": float(np.percentile(a, 90)),
            "p99_ms": float(np.percentile(a, 99)), "mean_ms": float(a.mean())}


class ClipRow:
    """One timed row: a tracker on the clip (cycled, re-initialised at its end), tracked in chunks so
    that rows can take turns (``--rounds``). Rows measured one after another on a shared host read its
    drift as differences between rows; taking turns spreads every row over the whole run, and the
    per-round figures give each ratio from frames timed minutes, not tens of minutes, apart.

    OpenCV's thread pool is process-wide and every row uses it (the crop; NanoTrack runs on cv2.dnn), so
    each row sets its own count before its frames: ``opencv_threads``, OpenCV's own default unless the
    row's engine is OpenCV DNN pinned to a count. Without that, the OpenCV DNN row's
    ``cv2.setNumThreads(1)`` would hold for the whole run: NanoTrack and every crop on one OpenCV thread
    whenever ``--backends opencv`` is given (measured: NanoTrack 180 FPS beside it, 208 without)."""

    opencv_threads = OPENCV_DEFAULT_THREADS

    def __init__(self, frames, box, warmup: int) -> None:
        self.frames, self.box, self.seq, self.i = frames, box, frames[1:], 0
        self.times: list[float] = []
        self.round_fps: list[float] = []
        # each turn's first frame apart from the rest: it follows another row's turn and the settle pause
        # (cold caches, pool threads asleep), which a tracker running alone would pay once, not every turn
        self.turn_first: list[float] = []
        self.turn_rest: list[float] = []
        self.init()
        self._advance(warmup, record=False)

    def init(self) -> None:
        raise NotImplementedError

    def track_one(self, frame, record: bool) -> float:
        raise NotImplementedError

    def _advance(self, n: int, record: bool) -> list[float]:
        cv2.setNumThreads(self.opencv_threads)
        out = []
        for _ in range(n):
            if self.i and self.i % len(self.seq) == 0:
                self.init()
            out.append(self.track_one(self.seq[self.i % len(self.seq)], record))
            self.i += 1
        return out

    def run(self, n: int) -> None:
        ts = self._advance(n, record=True)
        self.times += ts
        if ts:
            self.round_fps.append(len(ts) / sum(ts))
            self.turn_first.append(ts[0])
            self.turn_rest += ts[1:]

    def result(self) -> dict:
        return {"frames": len(self.times), **percentiles(self.times), "fps": 1.0 / statistics.fmean(self.times),
                "round_fps": self.round_fps, **turn_split(self.turn_first, self.turn_rest)}


def turn_split(first: list[float], rest: list[float]) -> dict:
    """Mean latency of the turns' first frames and of the rest, and the FPS of the rest alone: how much
    of a row's time is the price of taking turns with other rows (seconds in, milliseconds out)."""
    out = {"turn_first_ms": 1000 * statistics.fmean(first) if first else None,
           "turn_rest_ms": 1000 * statistics.fmean(rest) if rest else None}
    out["fps_turn_rest"] = 1000 / out["turn_rest_ms"] if rest else None
    return out


class TrackerRow(ClipRow):
    """matrack-rt's ``Tracker`` on a backend, each ``track`` call timed with its parts."""

    def __init__(self, backend, frames, box, warmup: int, **options) -> None:
        self.backend, self.timed = backend, TimedBackend(backend)
        if getattr(backend, "name", "") == "opencv" and getattr(backend, "threads", None):
            # the count the OpenCV DNN engine was built for, per turn: setting it around every graph run
            # inside the backend instead would restart OpenCV's pool twice a frame (~50 us a switch here)
            self.opencv_threads = backend.threads
        self.tracker = Tracker(self.timed, **options)
        self.g1: list[float] = []
        self.ntc: list[float] = []
        self.crops: list[float] = []
        self.decodes: list[float] = []
        super().__init__(frames, box, warmup)

    def init(self) -> None:
        self.tracker.init(self.frames[0], self.box)

    def track_one(self, f, record: bool) -> float:
        timed = self.timed
        prev = self.tracker.last_result.box if record else None  # where this frame's search crop is taken
        n_g1, n_ntc = len(timed.g1), len(timed.ntc)
        t = time.perf_counter()
        self.tracker.track(f)
        dt = time.perf_counter() - t
        if not record:
            return dt
        self.g1.append(timed.g1[-1] if len(timed.g1) > n_g1 else 0.0)
        self.ntc.append(timed.ntc[-1] if len(timed.ntc) > n_ntc else 0.0)
        # the crop and the decode of this very frame, re-run standalone to time them
        m = self.backend.metadata
        t = time.perf_counter()
        crop(f, crop_info(np.array(prev), m.search_factor, m.search_size, m.search_min_side))[None]
        self.crops.append(time.perf_counter() - t)
        out = timed.last_maps
        t = time.perf_counter()
        decode_peak(out["score_map"][0, 0], out["size_map"][0], out["offset_map"][0], self.tracker.window)
        self.decodes.append(time.perf_counter() - t)
        return dt

    def result(self) -> dict:
        mean = statistics.fmean
        tot = mean(self.times)
        res = {**super().result(), "fps_p50": 1000.0 / percentiles(self.times)["p50_ms"],
               "graph1_ms": 1000 * mean(self.g1), "ntc_ms": 1000 * mean(self.ntc),
               "ntc_runs": int(sum(1 for x in self.ntc if x > 0)),
               "crop_ms": 1000 * mean(self.crops), "decode_ms": 1000 * mean(self.decodes)}
        res["outside_sessions_ms"] = 1000 * tot - res["graph1_ms"] - res["ntc_ms"]
        res["python_other_ms"] = res["outside_sessions_ms"] - res["crop_ms"] - res["decode_ms"]
        res["outside_sessions_fraction"] = res["outside_sessions_ms"] / (1000 * tot)
        return res


class NanoTrackRow(ClipRow):
    """OpenCV's TrackerNano with the NanoTrack v2 files, on the same frames."""

    def __init__(self, folder: str, frames, box, warmup: int) -> None:
        from matrack_rt.eval.trackers import TrackerSpec

        self.tracker = TrackerSpec("nano", folder).build()
        super().__init__(frames, box, warmup)

    def init(self) -> None:
        self.tracker.init(self.frames[0], self.box)

    def track_one(self, f, record: bool) -> float:
        t = time.perf_counter()
        self.tracker.track(f)
        return time.perf_counter() - t


class TorchRow(TrackerRow):
    """The torch reference model behind the same tracker logic, at its own thread count (a process-wide
    torch setting, so set before each turn)."""

    def __init__(self, threads: int, backend, frames, box, warmup: int) -> None:
        import torch

        self.threads, self._torch = threads, torch
        torch.set_num_threads(threads)
        super().__init__(backend, frames, box, warmup)

    def run(self, n: int) -> None:
        self._torch.set_num_threads(self.threads)
        super().run(n)


def chunks(n: int, rounds: int) -> list[int]:
    """``n`` frames split into ``rounds`` near-equal chunks (the first ones one frame longer)."""
    return [n // rounds + (1 if r < n % rounds else 0) for r in range(rounds)]


def turn_order(n_rows: int, round_index: int) -> list[int]:
    """The rows' order in one round: a fresh (seeded) permutation each round, so that a row does not
    keep following the same neighbour. Rotating a fixed order did keep it: a row that runs
    right after a multi-thread row shares the cores with that row's idle pool threads while they still
    spin, and read 0.77x an identical row (with --spin off they agree)."""
    return [int(j) for j in np.random.default_rng(round_index).permutation(n_rows)]


def run_rounds(rows: list[tuple[ClipRow, int]], rounds: int, log=print, settle_s: float = 0.0) -> None:
    """Each (row, frames) tracks its frames in ``rounds`` turns in :func:`turn_order`, pausing
    ``settle_s`` (untimed) after each turn so the row's spinning threads go to sleep before the next row."""
    plan = [chunks(n, rounds) for _, n in rows]
    for r in range(rounds):
        for j in turn_order(len(rows), r):
            rows[j][0].run(plan[j][r])
            if settle_s:
                time.sleep(settle_s)
        log(f"  round {r + 1}/{rounds} done", flush=True)


def round_ratio(a: dict, b: dict, resamples: int = 2000) -> dict:
    """Ratio of two rows' FPS round by round (frames timed close together): median, min and max, and
    a 95% bootstrap interval of the median over the rounds (seeded: the same rounds give the same
    interval). ``verdict`` reads the interval against 1.0: on this kind of shared host a median of
    0.96x or 1.09x alone cannot tell a slower tracker from host noise, the interval can."""
    rs = np.array([x / y for x, y in zip(a["round_fps"], b["round_fps"])], np.float64)
    if rs.size == 0:
        return {}
    out = {"median": float(np.median(rs)), "min": float(rs.min()), "max": float(rs.max()), "rounds": int(rs.size)}
    if rs.size >= 4:  # fewer rounds: a resampled median is one of three values, no interval to speak of
        picks = np.random.default_rng(0).integers(0, rs.size, (resamples, rs.size))
        lo, hi = np.percentile(np.median(rs[picks], axis=1), [2.5, 97.5])
        out["median_ci95"] = [float(lo), float(hi)]
        out["verdict"] = "faster" if lo > 1.0 else "slower" if hi < 1.0 else "within noise"
    return out


def bench_tracker(backend, frames, box, n: int, warmup: int, **options) -> dict:
    """Track ``warmup + n`` frames in one go (a single row, no turns)."""
    row = TrackerRow(backend, frames, box, warmup, **options)
    row.run(n)
    return row.result()


def matmul_peak_gflops(threads: int, size: int = 1024, reps: int = 5, trials: int = 4) -> float:
    """fp32 MatMul throughput of onnxruntime on this machine (the compute ceiling per frame): the best of
    ``trials`` timings of ``reps`` products each. A peak is what the machine can do, so the best trial,
    not the mean: one 20-product mean read 108 to 169 GFLOP/s within one run."""
    from onnx import TensorProto, helper, numpy_helper

    w = numpy_helper.from_array(np.random.default_rng(0).standard_normal((size, size)).astype(np.float32), "w")
    graph = helper.make_graph([helper.make_node("MatMul", ["a", "w"], ["c"])], "mm",
                              [helper.make_tensor_value_info("a", TensorProto.FLOAT, [size, size])],
                              [helper.make_tensor_value_info("c", TensorProto.FLOAT, [size, size])], [w])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    s = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    a = np.random.default_rng(1).standard_normal((size, size)).astype(np.float32)
    for _ in range(3):
        s.run(None, {"a": a})
    best = 0.0
    for _ in range(trials):
        t = time.perf_counter()
        for _ in range(reps):
            s.run(None, {"a": a})
        best = max(best, 2 * size ** 3 * reps / (time.perf_counter() - t) / 1e9)
    return best


def side_by_side(calls: dict, n: int, rounds: int, settle_s: float = 0.0) -> dict[str, dict]:
    """Run each of ``calls`` (name -> no-argument callable) ``n`` times, split into ``rounds`` turns
    (:func:`chunks`, a fresh :func:`turn_order` each round, an untimed ``settle_s`` pause after each
    turn), so that a ratio of two calls compares runs timed close together (:func:`round_ratio`).
    Returns per name: ``fps`` over all its runs and ``round_fps``, one reading per round."""
    if n < rounds or rounds < 1:
        raise ValueError(f"need at least one run per round: n={n}, rounds={rounds}")
    names = list(calls)
    plan = chunks(n, rounds)
    spent = {k: 0.0 for k in names}
    per_round: dict[str, list[float]] = {k: [] for k in names}
    for r in range(rounds):
        for j in turn_order(len(names), r):
            k = names[j]
            t = time.perf_counter()
            for _ in range(plan[r]):
                calls[k]()
            dt = time.perf_counter() - t
            spent[k] += dt
            per_round[k].append(plan[r] / dt)
            if settle_s:
                time.sleep(settle_s)
    return {k: {"fps": n / spent[k], "round_fps": per_round[k]} for k in names}


def bench_targets(counts: list[int], frames: list[np.ndarray], box, n: int, rounds: int, settle_s: float = 0.0,
                  model_path: Path | None = None, batched_path: Path | None = None) -> list[dict]:
    """N targets per frame, three ways, taking turns frame by frame (:func:`side_by_side`): one MultiTracker
    (one batched graph-1 call), N ``Tracker``s sharing one loaded model, and N ``Tracker()`` as a user writes
    them. The targets are the clip's box and N - 1 boxes of its size spread over the frame (the evaluation's
    ``companion_boxes``); each call tracks one frame for every target, so ``fps`` is frames a second."""
    from matrack_rt import MultiTracker
    from matrack_rt.eval.trackers import companion_boxes
    from matrack_rt.loader import default_model_path as shipped

    single = onnx_model(model_path or shipped())
    batched = onnx_model(batched_path or shipped(batched=True))
    rows = []
    for count in counts:
        boxes = [np.array(box, np.float64)] + companion_boxes(box, frames[0].shape[:2], count - 1)
        multi = MultiTracker(batched)
        for b in boxes:
            multi.add(frames[0], b)
        contenders = {"multi": multi, "separate": [Tracker(single) for _ in boxes],
                      "default": [Tracker() for _ in boxes] if model_path is None else None}
        contenders = {k: v for k, v in contenders.items() if v is not None}
        for name in ("separate", "default"):
            for t, b in zip(contenders.get(name, ()), boxes):
                t.init(frames[0], b)

        def stepper(contender):
            index = [0]

            def step():
                index[0] = index[0] % (len(frames) - 1) + 1
                if isinstance(contender, list):
                    for t in contender:
                        t.track(frames[index[0]])
                else:
                    contender.track(frames[index[0]])
            return step

        calls = {k: stepper(v) for k, v in contenders.items()}
        for call in calls.values():  # warm-up, untimed
            for _ in range(3):
                call()
        timed = side_by_side(calls, n, rounds, settle_s)
        row = {"targets": count, "threads": single.intra_op_threads,
               **{f"{k}_frame_ms": 1000 / v["fps"] for k, v in timed.items()},
               **{f"{k}_targets_per_s": count * v["fps"] for k, v in timed.items()},
               "multi_vs_separate_by_round": round_ratio(timed["multi"], timed["separate"]),
               "round_fps": {k: v["round_fps"] for k, v in timed.items()}}
        if "default" in timed:
            row["default_vs_separate_by_round"] = round_ratio(timed["default"], timed["separate"])
        rows.append(row)
        ratio = row["multi_vs_separate_by_round"]
        print(f"  {count:>2} targets: MultiTracker {row['multi_targets_per_s']:.0f} targets/s, {count} Trackers sharing "
              f"one model {row['separate_targets_per_s']:.0f}"
              + (f", {count} x Tracker() {row['default_targets_per_s']:.0f}" if "default" in timed else "")
              + f" | MultiTracker {ratio['median']:.2f}x by round ({ratio.get('verdict', '')})")
    return rows


def bench_configs(names: list[str], threads: int, frames: int, rounds: int = 10, settle_s: float = 0.2) -> list[dict]:
    import torch

    from matrack_rt.model import build_model, count_parameters
    from matrack_rt.model.matrack import count_graph_flops
    from matrack_rt.model.export import export_graphs

    # The peak is measured before and after every configuration: on a shared host it drifts, and a
    # fraction computed from one early reading would say more about the host than about the graph. The
    # fraction is taken against the higher of the two (a conservative share).
    peaks = [matmul_peak_gflops(threads)]
    rows = []
    torch.set_num_threads(threads)
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            model = build_model(name, seed=0).eval()
            flops = count_graph_flops(model)[0]  # graph 1: what runs on every frame
            g1, _ = export_graphs(model, Path(tmp) / f"{name}.onnx")
            om = OnnxModel(g1, providers=["CPUExecutionProvider"], intra_op_threads=threads)
            crops = model.example_inputs()
            with torch.no_grad():
                tokens = model.encode_templates(crops["template_static"], crops["template_dynamic"])
            tin = {"template_tokens": tokens, "search": crops["search"]}
            ins = {k: v.numpy() for k, v in tin.items()}
            # ViT-B runs about one frame a second here: a tenth of the frames, one or more per round
            n = max(rounds, frames if model.config.embed_dim < 768 else frames // 10)

            def torch_call():
                with torch.no_grad():
                    model.predict_tokens(**tin)

            engines = {"ort": lambda: om.run_graph1(**ins), "torch": torch_call}
            for call in engines.values():  # warm-up, untimed
                for _ in range(2):
                    call()
            # The two engines take turns: timed one after the other (5 onnxruntime frames, then 3 torch
            # frames) on a drifting host, base read 0.8 vs 1.0 FPS; interleaved, the same graphs read
            # onnxruntime 1.07-1.13x torch in four runs
            timed = side_by_side(engines, n, rounds, settle_s)
            ort_fps, torch_fps = timed["ort"]["fps"], timed["torch"]["fps"]
            gflops = flops / 1e9
            peaks.append(matmul_peak_gflops(threads))
            peak = float(max(peaks[-2:]))  # the higher of the readings just before and just after this row
            rows.append({"config": name, "params_m": count_parameters(model) / 1e6, "gflops": gflops,
                         "tokens": model.config.layout.total, "frames": n, "ort_fps": ort_fps, "torch_fps": torch_fps,
                         "ort_round_fps": timed["ort"]["round_fps"], "torch_round_fps": timed["torch"]["round_fps"],
                         "ort_vs_torch_by_round": round_ratio(timed["ort"], timed["torch"]),
                         "ort_fraction_of_peak": gflops * ort_fps / peak, "matmul_peak_gflops": peak,
                         "matmul_peak_readings": peaks[-2:], "threads": threads})
            ratio = rows[-1]["ort_vs_torch_by_round"]
            ci = f" [{ratio['median_ci95'][0]:.2f}-{ratio['median_ci95'][1]:.2f}]" if "median_ci95" in ratio else ""
            print(f"  {name:<6} {rows[-1]['params_m']:6.1f}M {gflops:7.2f} GFLOPs  ort {ort_fps:7.1f} FPS "
                  f"({100 * rows[-1]['ort_fraction_of_peak']:.0f}% of {peak:.0f} GFLOP/s)  torch {torch_fps:6.1f} FPS  "
                  f"ort/torch {ratio['median']:.2f}x by round{ci}", flush=True)
            del om, model
    return rows


def _graph1_latency(path: Path, threads: int, level, n: int, iobinding: bool = False,
                    disabled: tuple[str, ...] = CPU_DISABLED_OPTIMIZERS) -> float:
    """Graph 1's median latency (ms) in its own CPU session; ``disabled``: the onnxruntime rewrites
    turned off (default: the runtime's choice)."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.graph_optimization_level = level
    s = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"], disabled_optimizers=list(disabled))
    rng = np.random.default_rng(0)
    feed = random_feeds(s, rng)
    names = [o.name for o in s.get_outputs()]
    if iobinding:
        b = s.io_binding()
        for k, v in feed.items():
            b.bind_cpu_input(k, v)
        for o in names:
            b.bind_output(o, "cpu")
        call = lambda: s.run_with_iobinding(b)  # noqa: E731
    else:
        call = lambda: s.run(names, feed)  # noqa: E731
    for _ in range(10):
        call()
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        call()
        ts.append(time.perf_counter() - t)
    return 1000 * float(np.median(ts))


def ablations(path: Path, frames, box, threads: int, n: int) -> dict:
    """Measured alternatives to what the runtime does (the 'before' of each speed decision)."""
    lv = ort.GraphOptimizationLevel
    out = {f"graph1_p50_ms_opt_{name}": _graph1_latency(path, threads, level, n)
           for name, level in (("all", lv.ORT_ENABLE_ALL), ("basic", lv.ORT_ENABLE_BASIC), ("disabled", lv.ORT_DISABLE_ALL))}
    out["graph1_p50_ms_iobinding"] = _graph1_latency(path, threads, lv.ORT_ENABLE_ALL, n, iobinding=True)
    # every onnxruntime rewrite on, those the runtime turns off included (session.CPU_DISABLED_OPTIMIZERS);
    # the two rows alternate, so a host that drifts drifts for both
    runtime, every = [], []
    for _ in range(5):
        runtime.append(_graph1_latency(path, threads, lv.ORT_ENABLE_ALL, max(n // 5, 20)))
        every.append(_graph1_latency(path, threads, lv.ORT_ENABLE_ALL, max(n // 5, 20), disabled=()))
    out["graph1_p50_ms_runtime_rewrites"] = statistics.median(runtime)
    out["graph1_p50_ms_every_rewrite"] = statistics.median(every)
    # Normalization in numpy instead of inside the graph: the per-frame work it would add outside
    # the session (search crop only; templates could be cached).
    om = OnnxModel(path, providers=["CPUExecutionProvider"], intra_op_threads=threads)
    m = om.metadata
    x = crop(frames[1], crop_info(np.array(box), m.search_factor, m.search_size, m.search_min_side))
    mean = np.array([0.485, 0.456, 0.406], np.float32) * 255
    inv = 1.0 / (np.array([0.229, 0.224, 0.225], np.float32) * 255)
    t = time.perf_counter()
    for _ in range(n):
        y = cv2.cvtColor(x, cv2.COLOR_BGR2RGB).astype(np.float32)
        np.ascontiguousarray(((y - mean) * inv).transpose(2, 0, 1)[None])
    out["numpy_normalize_search_ms"] = 1000 * (time.perf_counter() - t) / n
    # The NTC graph (which also encodes the candidate template) on every frame instead of every 10th.
    every = bench_tracker(om, frames, box, n, 10, min_update_interval=1)
    default = bench_tracker(om, frames, box, n, 10)
    out["fps_ntc_every_frame"] = every["fps"]
    out["fps_ntc_every_10_frames"] = default["fps"]
    return out


def profile_graph1(path: Path, threads: int, n: int, top: int = 12) -> dict:
    """onnxruntime's per-node profile of graph 1 over ``n`` runs, summed by operator type: the top
    ops with their share of the node time and the node count per type; and the top single nodes
    (one heavy node hides inside its type's sum, e.g. the head's first conv among the stem's)."""
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.intra_op_num_threads = threads
    so.enable_profiling = True
    with tempfile.TemporaryDirectory() as tmp:
        so.profile_file_prefix = str(Path(tmp) / "g1")
        sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"],
                                    disabled_optimizers=list(CPU_DISABLED_OPTIMIZERS))  # as the runtime runs it
        rng = np.random.default_rng(0)
        feeds = random_feeds(sess, rng)
        for _ in range(n):
            sess.run(None, feeds)
        trace = json.loads(Path(sess.end_profiling()).read_text())
    by_op: dict[str, float] = {}
    by_node: dict[str, float] = {}
    op_of: dict[str, str] = {}
    for ev in trace:
        if ev.get("cat") == "Node" and ev.get("name", "").endswith("_kernel_time"):
            node = ev["name"].removesuffix("_kernel_time")
            op_of[node] = op = ev.get("args", {}).get("op_name", "?")
            by_op[op] = by_op.get(op, 0.0) + ev["dur"]
            by_node[node] = by_node.get(node, 0.0) + ev["dur"]
    total = sum(by_op.values()) or 1.0
    count = {op: sum(1 for o in op_of.values() if o == op) for op in by_op}

    def share(us: float) -> dict:
        return {"share": round(us / total, 4), "ms_per_run": round(us / 1000 / n, 4)}

    return {"runs": n, "node_ms_per_run": total / 1000 / n, "optimized_nodes": len(op_of),
            "top_ops": [{"op": op, **share(us), "nodes": count[op]}
                        for op, us in sorted(by_op.items(), key=lambda kv: -kv[1])[:top]],
            "top_nodes": [{"node": node, "op": op_of[node], **share(us)}
                          for node, us in sorted(by_node.items(), key=lambda kv: -kv[1])[:top]]}


def torch_backend_for(meta):
    import torch

    from matrack_rt.config import MATrackConfig
    from matrack_rt.model import MATrack
    from matrack_rt.model.torch_backend import TorchBackend

    torch.manual_seed(0)
    # Same configuration as the ONNX file; random weights (eager speed does not depend on them).
    return TorchBackend(MATrack(MATrackConfig.from_dict(meta.config)))


def drift(variants: dict[str, Path], k: int) -> dict:
    from matrack_rt.eval.metrics import dataset_scores, ope_scores
    from matrack_rt.synth import EVAL_SEED_BASE, make_sequence

    seqs = [make_sequence(EVAL_SEED_BASE + i, 120) for i in range(k)]
    out = {}
    for name, path in variants.items():
        model = OnnxModel(path, providers=["CPUExecutionProvider"])
        per = []
        for s in seqs:
            t = Tracker(model)
            t.init(s.frames[0], s.boxes[0])
            boxes = [s.boxes[0]] + [t.track(f).box for f in s.frames[1:]]
            per.append(ope_scores(np.array(boxes), s.boxes))
        d = dataset_scores(per)
        out[name] = {"auc": d["auc"], "precision": d["precision"], "norm_precision": d["norm_precision"], "sequences": k}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, help="graph-1 .onnx (default: the shipped model)")
    ap.add_argument("--video", help="benchmark on this video instead of the synthetic clip")
    ap.add_argument("--box", help="x,y,w,h of the target in the video's first frame")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=5,
                    help="rows take turns in this many rounds, so host drift affects every row alike (1: one row after another)")
    ap.add_argument("--settle-ms", type=float, default=200.0,
                    help="untimed pause after each row's turn, so its idle threads stop spinning before the next row")
    ap.add_argument("--threads", default="default,1,2",
                    help="comma-separated graph-1 intra-op thread counts; 'default' = what Tracker() picks")
    ap.add_argument("--spin", default="on", help="comma-separated: on, off (intra-op threads spinning while idle)")
    ap.add_argument("--backends", default="", help="also run graph 1 + NTC on these engines: openvino, openvino-bf16, opencv")
    ap.add_argument("--baseline-model", type=Path, help="also run this model's variants in the same run (e.g. the previous shipped model)")
    ap.add_argument("--providers", help="comma-separated providers (default: every available one)")
    ap.add_argument("--variants", default="fp32,int8,int8h,int8s,fp16", help="precision variants to run when their files exist")
    ap.add_argument("--no-torch", action="store_true", help="skip the torch reference")
    ap.add_argument("--peer-nanotrack", help="folder with NanoTrack v2's backbone/head ONNX for cv2.TrackerNano")
    ap.add_argument("--configs", help="also benchmark these named configurations (random weights)")
    ap.add_argument("--config-frames", type=int, default=50)
    ap.add_argument("--config-rounds", type=int, default=10,
                    help="turns onnxruntime and torch take per configuration (base: at least one frame each)")
    ap.add_argument("--targets", help="also time N targets a frame for these N (e.g. 1,2,4,8,16): one MultiTracker "
                    "against N Trackers sharing one model and N Tracker(), taking turns")
    ap.add_argument("--targets-frames", type=int, default=200, help="frames per contender and N in the targets table")
    ap.add_argument("--batch-model", type=Path, help="the MultiTracker's graph 1 in the targets table (default: the "
                    "shipped batch-axis export, models/matrack_edge_batch.int8.onnx)")
    ap.add_argument("--drift-sequences", type=int, default=0, help="AUC of each variant on K held-out synthetic sequences")
    ap.add_argument("--ablations", action="store_true", help="also measure the alternatives the runtime rejected")
    ap.add_argument("--raw-graphs", help="comma-separated [label=]path of graph-1 files to time alone beside the "
                    "shipped int8 graph (e.g. the same weights exported in an older graph format)")
    ap.add_argument("--profile", action="store_true", help="onnxruntime's per-operator profile of graph 1 (1 thread)")
    ap.add_argument("--json", type=Path, help="write all results here")
    args = ap.parse_args(argv)
    if args.settle_ms < 0:
        ap.error(f"--settle-ms must be >= 0, got {args.settle_ms}")
    if args.rounds < 1 or args.frames < 1:
        ap.error(f"--rounds and --frames must be at least 1, got {args.rounds} and {args.frames}")
    try:
        target_counts = [int(v) for v in args.targets.split(",")] if args.targets else []
    except ValueError:
        ap.error(f"--targets must be comma-separated counts, got {args.targets!r}")
    if any(c < 1 for c in target_counts) or (target_counts and args.targets_frames < args.rounds):
        ap.error("--targets counts must be >= 1 and --targets-frames at least --rounds")
    if args.configs and (args.config_rounds < 1 or args.config_frames < 1):
        ap.error(f"--config-rounds and --config-frames must be at least 1, got {args.config_rounds} and {args.config_frames}")
    for name in args.configs.split(",") if args.configs else ():
        if name not in CONFIGS:
            ap.error(f"--configs: unknown configuration {name!r}; expected names from {sorted(CONFIGS)}")

    def split_variant(path: Path) -> tuple[Path, str]:
        """(the pair's fp32 graph, the variant ``path`` is)."""
        for v, suffix in VARIANT_SUFFIX.items():
            if suffix and path.name.endswith(suffix + ".onnx"):
                return path.with_name(path.name[: -len(suffix + ".onnx")] + ".onnx"), v
        return path, "fp32"

    model, default_variant = split_variant(args.model or default_model_path())
    try:  # what Tracker() loads: the shipped default file's variant when this is the shipped model
        shipped, shipped_variant = split_variant(default_model_path())
        if model.resolve() == shipped.resolve():
            default_variant = shipped_variant
    except ModelFileError:  # no shipped model in this install: the file given is what a user loads
        pass
    frames, box, source = load_frames(args)
    threads = [None if t == "default" else int(t) for t in args.threads.split(",")]
    spins = [{"on": True, "off": False}[v] for v in args.spin.split(",")]
    providers = args.providers.split(",") if args.providers else [p for p in ort.get_available_providers() if p != "AzureExecutionProvider"]
    def variants_of(m: Path, label: str = "") -> dict:
        found = {}
        for v in args.variants.split(","):
            p = m.with_name(m.name[: -len(".onnx")] + VARIANT_SUFFIX[v] + ".onnx")
            if p.is_file() and find_ntc_path(p).is_file():
                found[label + v] = p
        return found

    variants = variants_of(model)
    runs = dict(variants)
    if args.baseline_model:
        runs.update(variants_of(args.baseline_model, "base:"))
    report = {"command": " ".join(["python", "benchmarks/fps.py", *(sys.argv[1:] if argv is None else argv)]),
              "machine": machine(), "model": str(model), "source": source, "frames": args.frames,
              "warmup": args.warmup, "results": [], "torch": [], "peer": None, "configs": [], "ratios": {}}
    print(f"{report['machine']['cpu']} | {report['machine']['cores']} cores | "
          f"{' '.join(report['machine']['isa']) or 'no listed ISA flags'} | onnxruntime {ort.__version__}")
    print(f"model {model} | {source} | {args.frames} frames after {args.warmup} warm-up")
    hdr = f"{'variant':<10}{'provider':<21}{'thr':>4}{'FPS':>8}{'p50':>7}{'p90':>7}{'p99':>7}{'graph1':>8}{'ntc':>6}{'crop':>6}{'decode':>7}{'other':>6}{'outside':>8}"
    # Build every row first (sessions stay open), then time them taking turns: see ClipRow.
    rows: list[tuple[str, dict, ClipRow, int]] = []  # (kind: ours/torch/peer, the row's JSON fields, the row, frames)
    for v, path in runs.items():
        for prov in providers:
            for th, spin in ((t, sp) for t in threads for sp in spins):
                try:
                    # through the loader: the default row gets this machine's calibration, as Tracker() does
                    om = onnx_model(path, providers=[prov] + (["CPUExecutionProvider"] if prov != "CPUExecutionProvider" else []),
                                    intra_op_threads=th, spin=spin)
                except Exception as exc:  # a provider that cannot load this variant is reported, not fatal
                    report["results"].append({"variant": v, "provider": prov, "threads": th, "error": str(exc)})
                    continue
                label = "default" if th is None else th
                rows.append(("ours", {"variant": v, "model": path.name, "provider": prov, "threads": label,
                              "resolved_threads": om.intra_op_threads, "spin": spin, "precision": om.metadata.precision},
                             TrackerRow(om, frames, box, args.warmup), args.frames))
    for kind in [b for b in args.backends.split(",") if b]:
        from matrack_rt.loader import make_backend

        opts = {"precision": "bf16"} if kind == "openvino-bf16" else {}
        try:
            be = make_backend(kind.split("-")[0], model, threads=1, **opts)
        except Exception as exc:  # a missing optional engine is reported, not fatal
            report["results"].append({"variant": "fp32", "provider": kind, "threads": 1, "error": str(exc)})
            print(f"{kind}: {exc}")
            continue
        rows.append(("ours", {"variant": "bf16" if kind == "openvino-bf16" else "fp32", "model": model.name, "provider": kind,
                      "threads": 1, "resolved_threads": 1, "spin": True, "precision": getattr(be, "precision", "f32")},
                     TrackerRow(be, frames, box, args.warmup), args.frames))
    # Tracker() on a machine whose calibration chose another engine (`matrack-rt calibrate --engines`):
    # that engine is what a user gets, so it is the default row
    calibrated_row = None
    if None in threads:
        from matrack_rt.backends import engine_label
        from matrack_rt.calibration import calibrated_engine
        from matrack_rt.loader import ENGINES, load_model

        default_file = args.model or default_model_path()
        choice = calibrated_engine(default_file, OnnxModel(default_file).metadata.model_id, ENGINES)
        if choice:
            be = load_model(None, default_file)
            calibrated_row = {"variant": "calib", "model": choice[2].name, "provider": choice[0], "threads": "default",
                              "resolved_threads": choice[1], "spin": True, "precision": getattr(be, "precision", "?"),
                              "engine": engine_label(be)}
            rows.append(("ours", calibrated_row, TrackerRow(be, frames, box, args.warmup), args.frames))
    if not args.no_torch:
        try:
            backend = torch_backend_for(OnnxModel(model, providers=["CPUExecutionProvider"]).metadata)
            for th in sorted({t for t in threads if t}):
                rows.append(("torch", {"variant": "torch-eager", "threads": th}, TorchRow(th, backend, frames, box, min(10, args.warmup)),
                             max(10, args.frames // 3)))
        except ImportError:
            print("torch not installed: no torch reference row")
    if args.peer_nanotrack:
        rows.append(("peer", {"name": "cv2.TrackerNano (NanoTrack v2)"},
                     NanoTrackRow(args.peer_nanotrack, frames, box, args.warmup), args.frames))
    rounds = min(args.rounds, min((n for *_, n in rows), default=1))  # no empty turns
    report["rounds"] = rounds
    print(f"{len(rows)} rows, {rounds} rounds of turns")
    report["settle_ms"] = args.settle_ms
    run_rounds([(row, n) for *_, row, n in rows], rounds, settle_s=args.settle_ms / 1000)
    print(hdr)
    for kind, fields, row, _ in rows:
        r = {**fields, **row.result()}
        if kind == "peer":
            report["peer"] = r
            print(f"{'peer':<7}{'cv2.TrackerNano':<24}{'':>4}{r['fps']:>8.1f}{r['p50_ms']:>7.2f}{r['p90_ms']:>7.2f}{r['p99_ms']:>7.2f}")
        elif kind == "torch":
            report["torch"].append(r)
            print(f"{'torch':<7}{'eager (reference)':<24}{r['threads']:>4}{r['fps']:>8.1f}{r['p50_ms']:>7.2f}{r['p90_ms']:>7.2f}"
                  f"{r['p99_ms']:>7.2f}{r['graph1_ms']:>8.2f}{r['ntc_ms']:>6.2f}", flush=True)
        else:
            report["results"].append(r)
            th = r["threads"]
            thr = f"{th if th != 'default' else 'd' + str(r['resolved_threads'])}{'' if r['spin'] else 's'}"
            print(f"{r['variant']:<10}{r['provider']:<21}{thr:>4}{r['fps']:>8.1f}{r['p50_ms']:>7.2f}{r['p90_ms']:>7.2f}"
                  f"{r['p99_ms']:>7.2f}{r['graph1_ms']:>8.2f}{r['ntc_ms']:>6.2f}{r['crop_ms']:>6.2f}{r['decode_ms']:>7.3f}"
                  f"{r['python_other_ms']:>6.2f}{100 * r['outside_sessions_fraction']:>7.1f}%", flush=True)
    # ratios, all from this run
    cpu = {(r["variant"], r["threads"]): r for r in report["results"]
           if r.get("provider") == "CPUExecutionProvider" and "fps" in r and r.get("spin", True)}
    for th in [t if t is not None else "default" for t in threads]:
        t = next((r for r in report["torch"] if r["threads"] == th), None)
        if ("fp32", th) in cpu and t:
            report["ratios"][f"ort_fp32_vs_torch_eager_threads{th}"] = cpu[("fp32", th)]["fps"] / t["fps"]
        for v in ("int8", "int8h", "int8s", "fp16"):
            if (v, th) in cpu and ("fp32", th) in cpu:
                report["ratios"][f"{v}_vs_fp32_threads{th}"] = cpu[(v, th)]["fps"] / cpu[("fp32", th)]["fps"]
        if report["peer"] and ("fp32", th) in cpu:
            report["ratios"][f"ort_fp32_vs_nanotrack_threads{th}"] = cpu[("fp32", th)]["fps"] / report["peer"]["fps"]
    for v in sorted({v for v, _ in cpu}):  # does a second thread ever slow a variant down?
        if (v, 1) in cpu and (v, 2) in cpu:
            report["ratios"][f"{v}_threads2_vs_threads1"] = cpu[(v, 2)]["fps"] / cpu[(v, 1)]["fps"]
    def best_of(rows):
        rows = [r for r in rows if "fps" in r]
        return max(rows, key=lambda r: r["fps"]) if rows else None

    ours = [r for r in report["results"] if not r["variant"].startswith("base:")]
    best, base_best = best_of(ours), best_of([r for r in report["results"] if r["variant"].startswith("base:")])
    # what Tracker() gets: the default model file's variant, default threads, spin on
    default = next((r for r in ours if r["variant"] == ("calib" if calibrated_row else default_variant)
                    and r["threads"] == "default" and r.get("spin", True) and "fps" in r), None)
    if best:
        pick = lambda r: {k: r[k] for k in ("variant", "model", "threads", "resolved_threads", "spin", "fps", "p50_ms")}  # noqa: E731
        summary = {"best": pick(best), "tracker_default": pick(default) if default else None}
        if default:
            summary["default_vs_best"] = default["fps"] / best["fps"]
            summary["default_vs_best_by_round"] = round_ratio(default, best)
        if report["peer"]:
            summary["best_vs_nanotrack"] = best["fps"] / report["peer"]["fps"]
            summary["best_vs_nanotrack_by_round"] = round_ratio(best, report["peer"])
            if default:
                summary["default_vs_nanotrack_by_round"] = round_ratio(default, report["peer"])
            # the same ratios without each turn's first frame (turn_split): a read of what switching rows costs
            # each tracker, beside the headline, never instead of it
            for name, row in (("best", best), ("default", default)):
                if row and row.get("fps_turn_rest") and report["peer"].get("fps_turn_rest"):
                    summary[f"{name}_vs_nanotrack_turn_rest"] = row["fps_turn_rest"] / report["peer"]["fps_turn_rest"]
        if base_best:
            summary["baseline_best"] = pick(base_best)
            summary["best_vs_baseline_best"] = best["fps"] / base_best["fps"]
            summary["best_vs_baseline_best_by_round"] = round_ratio(best, base_best)
        report["summary"] = summary
        print("summary: " + json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in summary.items()
                                        if not k.endswith("_by_round")}))
        for k, v in summary.items():
            if k.endswith("_by_round") and v:
                ci = (f", 95% interval {v['median_ci95'][0]:.2f}-{v['median_ci95'][1]:.2f}: {v['verdict']}"
                      if "median_ci95" in v else "")
                print(f"  {k}: median {v['median']:.2f}x (min {v['min']:.2f}, max {v['max']:.2f}, {v['rounds']} rounds{ci})")
    if report["ratios"]:
        print("ratios: " + ", ".join(f"{k} {v:.2f}x" for k, v in report["ratios"].items()))
    if args.configs:
        nmax = max(t for t in threads if t) if any(threads) else 1
        print(f"configurations ({nmax} threads, graph 1 only, random weights):")
        report["configs"] = bench_configs(args.configs.split(","), nmax, args.config_frames, args.config_rounds,
                                           args.settle_ms / 1000)
    if target_counts:
        print(f"targets per frame ({args.targets_frames} frames each, {args.rounds} rounds):")
        report["targets"] = bench_targets(target_counts, frames, box, args.targets_frames, args.rounds,
                                          args.settle_ms / 1000, args.model, args.batch_model)
    if args.ablations:
        report["ablations"] = ablations(model, frames, box, max([t for t in threads if t] or [1]), args.frames)
        print("ablations: " + ", ".join(f"{k} {v:.2f}" for k, v in report["ablations"].items()))
    if args.raw_graphs:
        # graph 1 files alone in plain onnxruntime sessions (any format, e.g. an older export of the
        # same weights): the before/after of a graph change, per frame, at each thread count
        pairs = [item.split("=", 1) for item in args.raw_graphs.split(",")]
        pairs = [("graph1", p[0]) if len(p) == 1 else p for p in pairs]
        this = variants.get("int8", model)
        pairs.append((f"this model {this.name}", str(this)))
        report["raw_graph1_p50_ms"] = {
            f"{label} t{t}": _graph1_latency(Path(path), t, ort.GraphOptimizationLevel.ORT_ENABLE_ALL, args.frames)
            for t in sorted({t for t in threads if t} or {1}) for label, path in pairs}
        print("graph 1 alone, p50 ms: " + ", ".join(f"{k} {v:.2f}" for k, v in report["raw_graph1_p50_ms"].items()))
    if args.profile:
        report["profile"] = {v: profile_graph1(p, 1, max(20, args.frames // 3)) for v, p in variants.items()}
        for v, prof in report["profile"].items():
            print(f"profile {v}: {prof['optimized_nodes']} nodes, " + ", ".join(
                f"{o['op']} {100 * o['share']:.0f}%" for o in prof["top_ops"][:6]))
    if args.drift_sequences:
        report["drift"] = drift(variants, args.drift_sequences)
        for v, d in report["drift"].items():
            print(f"accuracy {v:<6} AUC {100 * d['auc']:.1f}  P {100 * d['precision']:.1f}  P_norm {100 * d['norm_precision']:.1f}"
                  f"  ({d['sequences']} held-out synthetic night sequences)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
