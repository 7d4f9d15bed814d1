#!/usr/bin/env python
"""The shipped model on arm64, the CPUs it ships to, against this host: same inputs, same frames.

    sudo python benchmarks/arm64.py [--cache ~/.cache/matrack-rt/arm64] [--sequence ../shared/data/Crossing]
                                    [--frames 120] [--json benchmarks/results/arm64.json] [--no-setup]

Builds (once, ~5 minutes) or reuses a Debian arm64 root under ``--cache`` (debootstrap; arm64 binaries run
through qemu-user-static and binfmt_misc), installs the runtime in it as a board would (the project's own
wheel and the aarch64 wheels of numpy, opencv-python-headless, onnxruntime and tqdm, at this host's versions;
no torch, no compiler), then runs ``benchmarks/arm64_probe.py`` there and here and compares:
- each graph of each shipped variant on the same random inputs (fp32: within ``GRAPH_RTOL`` relative);
- tracking the same real frames: the largest box difference in px, the frames where ``ok`` or
  ``template_updated`` differ, each side's AUC (fp32: boxes within ``BOX_PX`` with the same ``ok`` and update
  frames; int8, whose integer kernels differ between CPUs: AUC within ``INT8_AUC_POINTS``).
Writes the JSON, prints a summary, exits 0 when every tolerance holds, 1 when one does not, and 2 with a
one-line reason, before anything slow, when this host cannot run arm64 binaries (not root, no qemu-user-static
or binfmt_misc, no debootstrap). Run it after any change to the runtime, the exporter or the quantization
recipe (README, "On the device").
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

import numpy as np

from matrack_rt.eval.metrics import ope_scores

ROOT = Path(__file__).resolve().parents[1]
GRAPH_RTOL = 1e-4
BOX_PX = 2.0
INT8_AUC_POINTS = 1.0
DEB_PACKAGES = "python3,python3-venv,python3-pip,ca-certificates"
RUNTIME_WHEELS = ("numpy", "onnxruntime", "opencv-python-headless", "tqdm")  # the runtime's dependencies
GUEST = "/tmp/matrack-arm64"  # where the wheels, the probe and the frames go inside the root


class HostCannot(Exception):
    """This host cannot run the check; the message says why, in one line."""


def _run(cmd: list[str], timeout: float, what: str, **kw) -> subprocess.CompletedProcess:
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, **kw)
    except FileNotFoundError as exc:
        raise HostCannot(f"{what}: {cmd[0]} not found") from exc
    except subprocess.TimeoutExpired as exc:
        raise HostCannot(f"{what}: no answer within {timeout:.0f} s") from exc
    if r.returncode != 0:
        tail = (r.stderr or r.stdout).strip().splitlines()[-1:] or ["(no output)"]
        raise HostCannot(f"{what} failed (exit {r.returncode}): {tail[0]}")
    return r


def binfmt_ready(binfmt_dir: Path) -> bool:
    entry = binfmt_dir / "qemu-aarch64"
    try:
        return entry.read_text().splitlines()[0].strip() == "enabled"
    except (OSError, IndexError):
        return False


def preflight(binfmt_dir: Path, setup: bool, need_debootstrap: bool, is_root: bool | None = None) -> None:
    """Raise HostCannot unless arm64 binaries can run here; with ``setup``, mount binfmt_misc and enable qemu's
    aarch64 handler first (both need root, as the chroot does)."""
    if not (os.geteuid() == 0 if is_root is None else is_root):
        raise HostCannot("needs root (chroot, bind mounts, binfmt_misc): run it with sudo")
    if not binfmt_ready(binfmt_dir) and setup:
        if not (binfmt_dir / "register").exists():
            _run(["mount", "-t", "binfmt_misc", "binfmt_misc", str(binfmt_dir)], 30, "mounting binfmt_misc")
        if not Path("/usr/bin/qemu-aarch64-static").is_file():
            raise HostCannot("no /usr/bin/qemu-aarch64-static: apt-get install qemu-user-static binfmt-support")
        _run(["update-binfmts", "--enable", "qemu-aarch64"], 30, "update-binfmts --enable qemu-aarch64")
    if not binfmt_ready(binfmt_dir):
        raise HostCannot(f"no enabled qemu-aarch64 handler in {binfmt_dir} (binfmt_misc mounted? "
                         "apt-get install qemu-user-static binfmt-support)")
    if need_debootstrap and shutil.which("debootstrap") is None:
        raise HostCannot("no debootstrap to build the arm64 root: apt-get install debootstrap")


def debian_mirror() -> str:
    """The Debian archive this host's apt already uses (the build reaches nothing else)."""
    for path in sorted(Path("/etc/apt").glob("sources.list.d/*.sources")) + [Path("/etc/apt/sources.list")]:
        try:
            text = path.read_text()
        except OSError:
            continue
        for line in text.splitlines():
            words = line.split()
            if words[:1] == ["URIs:"] and "debian-security" not in words[1]:
                return words[1]
            if words[:1] == ["deb"] and "debian-security" not in line:
                return next(w for w in words[1:] if w.startswith("http"))
    return "http://deb.debian.org/debian"


def ensure_root(root: Path) -> None:
    ready = root / ".matrack-ready"
    if ready.is_file():
        return
    if root.exists():
        shutil.rmtree(root)  # a half-built root from an interrupted run
    root.parent.mkdir(parents=True, exist_ok=True)
    print(f"building the arm64 root in {root} (debootstrap, ~5 minutes)", file=sys.stderr)
    _run(["debootstrap", "--arch=arm64", "--variant=minbase", f"--include={DEB_PACKAGES}", "bookworm", str(root),
          debian_mirror()], 1800, "debootstrap")
    ready.write_text("bookworm arm64\n")


def guest(root: Path, cmd: list[str], timeout: float, what: str) -> subprocess.CompletedProcess:
    """``cmd`` inside the arm64 root, with /proc bound (RSS, the CPU count). The host's /sys is not bound: its
    x86 CPU description crashes onnxruntime's cpuinfo under qemu-user (a segfault at import); without it
    onnxruntime warns that it cannot read the CPU's features and runs its baseline NEON kernels."""
    mounted = []
    try:
        for fs in ("proc",):
            target = root / fs
            if not os.path.ismount(target):
                _run(["mount", "--bind", f"/{fs}", str(target)], 30, f"binding /{fs}")
                mounted.append(target)
        chroot = shutil.which("chroot") or "/usr/sbin/chroot"  # the guest's PATH below is not searched for it
        return _run([chroot, str(root), *cmd], timeout, what, env={"PATH": "/usr/bin:/bin", "HOME": "/root"})
    finally:
        for target in reversed(mounted):
            subprocess.run(["umount", "-l", str(target)], capture_output=True)


def host_versions() -> dict[str, str]:
    return {name: metadata.version(name) for name in RUNTIME_WHEELS}


def install_runtime(root: Path, wheels: Path) -> dict:
    """The project's wheel and the aarch64 runtime wheels (this host's versions) in /opt/matrack of the root."""
    wheels.mkdir(parents=True, exist_ok=True)
    pins = [f"{k}=={v}" for k, v in host_versions().items()]
    py = "".join(platform.python_version_tuple()[:2])
    _run([sys.executable, "-m", "pip", "download", "-q", "--platform", "manylinux_2_28_aarch64", "--python-version",
          py, "--only-binary=:all:", "-d", str(wheels), *pins], 900, "pip download of the aarch64 wheels")
    with tempfile.TemporaryDirectory() as tmp:
        _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", tmp, str(ROOT)], 600, "pip wheel .")
        (wheel,) = Path(tmp).glob("matrack_rt-*.whl")
        size_mb = wheel.stat().st_size / 2**20
        dst = root / GUEST.lstrip("/") / "wheels"
        if dst.exists():
            shutil.rmtree(dst)
        shutil.copytree(wheels, dst)
        shutil.copy(wheel, dst)
    if not (root / "opt/matrack/bin/python").exists():
        guest(root, ["python3", "-m", "venv", "/opt/matrack"], 600, "python3 -m venv in the arm64 root")
    pip = ["/opt/matrack/bin/pip", "install", "-q", "--no-index", "--find-links", f"{GUEST}/wheels"]
    guest(root, [*pip, *pins], 1800, "installing the runtime wheels in the arm64 root")
    guest(root, [*pip, "--force-reinstall", "--no-deps", f"{GUEST}/wheels/{wheel.name}"], 600,
          "installing matrack-rt in the arm64 root")
    return {"wheel": wheel.name, "wheel_mb": round(size_mb, 2), "runtime_pins": pins}


def load(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def relative_error(a: np.ndarray, b: np.ndarray) -> float:
    """max |a - b| over max |b|: one figure per output, whatever its scale."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.abs(a - b).max() / max(float(np.abs(b).max()), 1e-12))


def compare(host: dict[str, np.ndarray], arm: dict[str, np.ndarray]) -> dict:
    """Per variant: graph errors, tracking differences, AUCs and verdicts (``host`` is the reference)."""
    gt = host["ground_truth"]
    out = {}
    for variant in ("fp32", "int8"):
        graphs: dict[str, float] = {}
        for key in sorted(k for k in host if k.startswith(f"{variant}/graph")):
            graph, name = key.split("/")[1], key.split("/")[3]
            graphs[f"{graph}/{name}"] = max(graphs.get(f"{graph}/{name}", 0.0), relative_error(arm[key], host[key]))
        hb, ab = host[f"{variant}/boxes"], arm[f"{variant}/boxes"]
        ok_diff = np.flatnonzero(host[f"{variant}/ok"] != arm[f"{variant}/ok"]).tolist()
        upd_diff = np.flatnonzero(host[f"{variant}/updated"] != arm[f"{variant}/updated"]).tolist()
        auc_host, auc_arm = (100 * ope_scores(b, gt)["auc"] for b in (hb, ab))
        row = {"graph_relative_error": graphs, "max_graph_relative_error": max(graphs.values()),
               "frames": len(hb), "max_box_diff_px": float(np.abs(hb - ab).max()),
               "frames_ok_differ": ok_diff, "frames_update_differ": upd_diff,
               "auc_host": round(auc_host, 2), "auc_arm64": round(auc_arm, 2),
               "auc_diff_points": round(auc_arm - auc_host, 2)}
        if variant == "fp32":
            checks = {f"graphs within {GRAPH_RTOL:g} relative": row["max_graph_relative_error"] <= GRAPH_RTOL,
                      f"boxes within {BOX_PX:g} px": row["max_box_diff_px"] <= BOX_PX,
                      "same ok and update frames": not ok_diff and not upd_diff}
        else:
            checks = {f"AUC within {INT8_AUC_POINTS:g} point": abs(row["auc_diff_points"]) <= INT8_AUC_POINTS}
        out[variant] = row | {"checks": checks, "passed": all(checks.values())}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "matrack-rt" / "arm64",
                    help="where the arm64 root and the wheels are kept between runs (not in the repository)")
    ap.add_argument("--sequence", default=str(ROOT.parent / "shared" / "data" / "Crossing"),
                    help="an OTB-layout sequence of real frames")
    ap.add_argument("--frames", type=int, default=120, help="frames to track (at least 100)")
    ap.add_argument("--json", type=Path, help="write the comparison here")
    ap.add_argument("--binfmt-dir", type=Path, default=Path("/proc/sys/fs/binfmt_misc"))
    ap.add_argument("--no-setup", action="store_true", help="do not mount binfmt_misc or enable qemu's handler")
    args = ap.parse_args(argv)
    if args.frames < 100:
        ap.error("--frames must be at least 100 (the tolerances are stated for 100 real frames)")
    if not (Path(args.sequence) / "img").is_dir():
        print(f"arm64: {args.sequence} is not an OTB-layout sequence (img/, groundtruth_rect.txt); pass --sequence",
              file=sys.stderr)
        return 2
    root = args.cache / "root"
    t0 = time.perf_counter()
    try:
        preflight(args.binfmt_dir, not args.no_setup, need_debootstrap=not (root / ".matrack-ready").is_file())
        ensure_root(root)
        machine = guest(root, ["python3", "-c", "import platform; print(platform.machine())"], 120,
                        "python3 in the arm64 root").stdout.strip()
        if machine != "aarch64":
            raise HostCannot(f"the root's python3 reports {machine!r}, not aarch64")
        install = install_runtime(root, args.cache / "wheels")
        work = root / GUEST.lstrip("/")
        shutil.copy(ROOT / "benchmarks" / "arm64_probe.py", work / "arm64_probe.py")
        if (work / "sequence").exists():
            shutil.rmtree(work / "sequence")
        shutil.copytree(args.sequence, work / "sequence")
        probe_args = ["--frames", str(args.frames)]
        t_arm = time.perf_counter()
        guest(root, ["/opt/matrack/bin/python", f"{GUEST}/arm64_probe.py", f"{GUEST}/sequence", f"{GUEST}/arm.npz",
                     *probe_args], 3600, "the probe in the arm64 root")
        t_arm = time.perf_counter() - t_arm
    except HostCannot as exc:
        print(f"arm64: {exc}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "arm64_probe.py"), args.sequence,
                            f"{tmp}/host.npz", *probe_args], capture_output=True, text=True)
        if r.returncode != 0:
            print(f"arm64: the host probe failed: {r.stderr.strip()[-500:]}", file=sys.stderr)
            return 1
        host = load(Path(tmp) / "host.npz")
    arm = load(work / "arm.npz")
    host_info, arm_info = (json.loads(str(d.pop("info"))) for d in (host, arm))
    result = {"command": "python benchmarks/arm64.py " + " ".join(argv if argv is not None else sys.argv[1:]),
              "sequence": Path(args.sequence).name, "tolerances": {"graph_rtol": GRAPH_RTOL, "box_px": BOX_PX,
                                                                   "int8_auc_points": INT8_AUC_POINTS},
              "host": host_info, "arm64": arm_info, "install": install,
              "frames_decoded_identically": host_info["frames_sha256"] == arm_info["frames_sha256"],
              "arm64_probe_seconds": round(t_arm, 1), "total_seconds": round(time.perf_counter() - t0, 1),
              "variants": compare(host, arm)}
    result["passed"] = all(v["passed"] for v in result["variants"].values())
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    for variant, row in result["variants"].items():
        verdict = ", ".join(f"{k}: {'yes' if v else 'NO'}" for k, v in row["checks"].items())
        print(f"{variant}: graphs {row['max_graph_relative_error']:.1e} relative, boxes {row['max_box_diff_px']:.2f} px, "
              f"ok/update frames differing {len(row['frames_ok_differ'])}/{len(row['frames_update_differ'])}, "
              f"AUC {row['auc_host']:.2f} here / {row['auc_arm64']:.2f} arm64 | {verdict}")
    print(f"arm64 ({arm_info['machine']}, onnxruntime {arm_info['onnxruntime']}) vs {host_info['machine']}: "
          f"{'PASS' if result['passed'] else 'FAIL'}")
    return 0 if result["passed"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
