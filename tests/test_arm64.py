"""benchmarks/arm64.py: its verdicts from the two probes' outputs, its refusal on a host that cannot run arm64
binaries, and (``-m arm64``) the whole check under emulation."""

import importlib.util
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("bench_arm64", ROOT / "benchmarks" / "arm64.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _probe_output(rng, frames=12, shift=0.0, flip_ok=(), graph_noise=0.0, int8_shift=0.0):
    """What arm64_probe.py writes, with the other side's differences put in by hand."""
    gt = np.tile([40.0, 30.0, 20.0, 16.0], (frames, 1)) + np.arange(frames)[:, None]
    out = {"ground_truth": gt}
    for variant, extra in (("fp32", shift), ("int8", int8_shift)):
        for i in range(2):
            out[f"{variant}/graph1/{i}/score_map"] = rng.random((1, 1, 7, 7)).astype(np.float32)
            out[f"{variant}/graph2/{i}/template_tokens"] = rng.standard_normal((1, 5, 4)).astype(np.float32)
        out[f"{variant}/boxes"] = gt + extra
        ok = np.ones(frames, bool)
        ok[list(flip_ok)] = False
        out[f"{variant}/ok"] = ok
        out[f"{variant}/updated"] = np.zeros(frames, bool)
    return out


def _perturbed(host, rng, shift=0.0, flip_ok=(), graph_noise=0.0, int8_shift=0.0):
    arm = {k: v.copy() for k, v in host.items()}
    for k in arm:
        if "/graph" in k:
            arm[k] = (arm[k] * (1 + graph_noise)).astype(arm[k].dtype)
    arm["fp32/boxes"] = arm["fp32/boxes"] + shift
    arm["int8/boxes"] = arm["int8/boxes"] + int8_shift
    arm["fp32/ok"][list(flip_ok)] = False
    return arm


@pytest.mark.parametrize("change, fp32_passes, int8_passes", [
    ({}, True, True),                                         # the same numbers on both sides
    ({"graph_noise": 5e-5}, True, True),                      # within 1e-4 relative
    ({"graph_noise": 5e-4}, False, True),                     # a graph beyond it fails fp32 (int8 is judged by AUC)
    ({"shift": 1.5}, True, True),                             # boxes 1.5 px apart: within 2 px
    ({"shift": 2.5}, False, True),                            # beyond 2 px
    ({"flip_ok": (5,)}, False, True),                         # one frame's ok differs
    ({"int8_shift": 8.0}, True, False),                       # the int8 run's AUC moves by more than a point
])
def test_compare_applies_each_tolerance(change, fp32_passes, int8_passes):
    rng = np.random.default_rng(3)
    host = _probe_output(rng)
    arm = _perturbed(host, rng, **change)
    res = _script().compare(host, arm)
    assert (res["fp32"]["passed"], res["int8"]["passed"]) == (fp32_passes, int8_passes), res
    assert res["fp32"]["frames"] == 12
    if "flip_ok" in change:
        assert res["fp32"]["frames_ok_differ"] == [5]
    if "shift" in change:
        assert res["fp32"]["max_box_diff_px"] == pytest.approx(change["shift"])


def test_relative_error_is_scale_free():
    m = _script()
    a = np.array([100.0, 200.0])
    assert m.relative_error(a * (1 + 1e-5), a) == pytest.approx(1e-5)
    assert m.relative_error(a * 1e-3 * (1 + 1e-5), a * 1e-3) == pytest.approx(1e-5)


@pytest.mark.parametrize("is_root, entry, message", [
    (False, "enabled", "needs root"),
    (True, None, "no enabled qemu-aarch64 handler"),
    (True, "disabled", "no enabled qemu-aarch64 handler"),
])
def test_preflight_refuses_a_host_that_cannot_run_arm64(tmp_path, is_root, entry, message):
    m = _script()
    if entry is not None:
        (tmp_path / "qemu-aarch64").write_text(f"{entry}\ninterpreter /usr/libexec/qemu-binfmt/aarch64-binfmt-P\n")
    with pytest.raises(m.HostCannot, match=message):
        m.preflight(tmp_path, setup=False, need_debootstrap=False, is_root=is_root)


def test_preflight_passes_an_enabled_handler(tmp_path):
    m = _script()
    (tmp_path / "qemu-aarch64").write_text("enabled\ninterpreter /usr/libexec/qemu-binfmt/aarch64-binfmt-P\n")
    m.preflight(tmp_path, setup=False, need_debootstrap=False, is_root=True)


def test_the_check_exits_with_a_one_line_reason_within_a_minute(tmp_path):
    """No arm64 support (an empty binfmt_misc folder, no set-up allowed): exit 2, one line, nothing slow."""
    seq = tmp_path / "seq"
    (seq / "img").mkdir(parents=True)
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "arm64.py"), "--sequence", str(seq),
                        "--binfmt-dir", str(tmp_path / "none"), "--no-setup", "--cache", str(tmp_path / "cache")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and time.monotonic() - t0 < 60
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("arm64: "), r.stderr
    assert not (tmp_path / "cache").exists()  # nothing built


@pytest.mark.parametrize("argv, message", [
    (["--frames", "50"], "--frames must be at least 100"),
])
def test_the_check_refuses_too_few_frames(argv, message):
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "arm64.py"), *argv], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and message in r.stderr


@pytest.mark.arm64
def test_arm64_gives_the_hosts_boxes_within_the_tolerances(tmp_path):
    """The whole check: an arm64 root under qemu-user (built once under ~/.cache), the wheel installed there,
    both shipped variants on the same inputs and real frames (about 10 minutes once the root exists)."""
    out = tmp_path / "arm64.json"
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "arm64.py"), "--json", str(out)],
                       capture_output=True, text=True, timeout=3600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    res = json.loads(out.read_text())
    assert res["arm64"]["machine"] == "aarch64" and res["host"]["machine"] != "aarch64"
    assert all(v["frames"] >= 100 and v["passed"] for v in res["variants"].values())
