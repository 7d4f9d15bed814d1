"""The runtime works where torch cannot be imported (what a device gets)."""

import subprocess
import sys

CODE = r"""
import builtins, sys
real_import = builtins.__import__
def guarded(name, *args, **kwargs):
    if name == "torch" or name.startswith("torch."):
        raise ImportError("torch is not available on this device")
    return real_import(name, *args, **kwargs)
builtins.__import__ = guarded
import numpy as np
from matrack_rt import Tracker
from matrack_rt.synth import make_sequence, SceneConfig
from matrack_rt.eval import ope_scores
import matrack_rt.weights
seq = make_sequence(1_000_001, 6, SceneConfig(width=200, height=150, backgrounds="procedural"))
t = Tracker(sys.argv[1])
t.init(seq.frames[0], seq.boxes[0])
for f in seq.frames[1:]:
    r = t.track(f)
assert "torch" not in sys.modules
print("ok", r.frame_index)
"""


def test_init_and_track_without_torch(micro_export):
    _, g1 = micro_export
    out = subprocess.run([sys.executable, "-c", CODE, str(g1)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok 5"
