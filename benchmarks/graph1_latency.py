"""Graph-1 latency of several files, interleaved rounds, same random inputs (onnxruntime, spinning).

    python benchmarks/graph1_latency.py A.onnx,B.onnx THREADS ROUNDS RUNS_PER_ROUND [OUT.json]

THREADS: comma-separated intra-op counts (suffix d: dynamic block base 4; x: no layout optimizations;
pN: parallel executor with N inter-op threads). Prints each file's median and its speed vs the first.
"""
import json, sys, time
import numpy as np
import onnxruntime as ort

paths = sys.argv[1].split(","); threads = sys.argv[2].split(",")
rounds, per = int(sys.argv[3]), int(sys.argv[4])
rng = np.random.default_rng(0)
sess = {}
for p in paths:
    for spec in threads:
        so = ort.SessionOptions(); t = spec
        if t.endswith("d"):  # dynamic block base 4 (finer work split across the pool)
            so.add_session_config_entry("session.dynamic_block_base", "4"); t = t[:-1]
        if t.endswith("x"):  # no layout (NCHWc) optimizations
            so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED; t = t[:-1]
        if t.startswith("p"):  # parallel executor: inter-op threads, 1 intra-op thread each
            so.execution_mode = ort.ExecutionMode.ORT_PARALLEL; so.inter_op_num_threads = int(t[1:])
            so.intra_op_num_threads = 1
        else:
            so.intra_op_num_threads = int(t); so.inter_op_num_threads = 1
        so.add_session_config_entry("session.intra_op.allow_spinning", "1")
        s = ort.InferenceSession(p, so, providers=["CPUExecutionProvider"])
        feeds = {}
        for i in s.get_inputs():
            shape = [d if isinstance(d, int) else 1 for d in i.shape]
            feeds[i.name] = (rng.integers(0, 256, shape).astype(np.uint8) if "uint8" in i.type
                             else rng.standard_normal(shape).astype(np.float32))
        for _ in range(30): s.run(None, feeds)
        sess[(p, spec)] = (s, feeds)
res = {k: [] for k in sess}
for r in range(rounds):
    for k, (s, f) in sess.items():
        ts = []
        for _ in range(per):
            t0 = time.perf_counter(); s.run(None, f); ts.append(time.perf_counter() - t0)
        res[k].append(float(np.median(ts)) * 1e3)
out = {f"{p}@{t}": {"median_ms": float(np.median(v)), "rounds_ms": [round(x, 3) for x in v]} for (p, t), v in res.items()}
base = paths[0]
for (p, t), v in res.items():
    ratio = np.median(np.array(res[(base, t)]) / np.array(v))
    print(f"{p:50s} t={t} median {np.median(v):.3f} ms  speed vs first {ratio:.3f}")
json.dump(out, open(sys.argv[5], "w"), indent=1) if len(sys.argv) > 5 else None
