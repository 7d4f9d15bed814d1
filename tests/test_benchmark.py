"""benchmarks/fps.py runs and writes its JSON (numbers are measured, never asserted as limits)."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_fps_benchmark_writes_json(micro_export, tmp_path):
    _, g1 = micro_export
    out = tmp_path / "fps.json"
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "fps.py"), "--model", str(g1), "--frames", "12",
                        "--warmup", "2", "--threads", "1", "--json", str(out), "--ablations"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads(out.read_text())
    assert rep["machine"]["cores"] >= 1 and rep["machine"]["onnxruntime"]
    (row,) = [x for x in rep["results"] if x["variant"] == "fp32"]
    for key in ("fps", "p50_ms", "p90_ms", "p99_ms", "graph1_ms", "ntc_ms", "crop_ms", "decode_ms",
                "outside_sessions_fraction"):
        assert row[key] >= 0 or key == "python_other_ms"
    assert row["frames"] == 12
    assert rep["torch"] and rep["torch"][0]["fps"] > 0
    assert "ort_fp32_vs_torch_eager_threads1" in rep["ratios"]
    assert "graph1_p50_ms_iobinding" in rep["ablations"]
