"""A target that vanishes: does the tracker say so, and hold its box?

One trial: a synthetic scene without look-alikes or occluders, the target placed at the view centre and
tracked for a few frames, then moved off the canvas. What users of ``ok`` rely on: it turns False within
a few frames once the target is gone, stays False, and the box stays where the target was instead of
jumping to clutter. ``tests/test_packaging.py`` asserts it on one scene for the shipped model;
``selection/vanish_probe.py`` runs it over many scenes for a candidate before it ships (a candidate can
pass every AUC criterion and fail this).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..synth import EVAL_SEED_BASE, Scene, SceneConfig, Split
from .metrics import on_target

TEST_SCENE_SEED = EVAL_SEED_BASE + 77  # the scene tests/test_packaging.py asserts on the shipped model

WITHIN_FRAMES = 5  # ok must turn False before this many frames after the target left
LOST_SHARE = 0.8  # and stay False on this share of the frames from then on
HOLD_SIDES = 3.0  # a lost frame's box centre within this many target sides (at least 8 px) of the held box


@dataclass(frozen=True)
class VanishTrial:
    seed: int
    scores: tuple[float, ...]  # per frame after the target left
    first_lost: int | None  # index of the first frame reported not ok
    lost_share: float  # share of not-ok frames from first_lost on (0 when never lost)
    box_held: bool  # every not-ok frame's box near the last box before the target left
    followed: bool = True  # the tracker was on the target (metrics.on_target) on the frame before it left

    @property
    def passed(self) -> bool:
        return (self.first_lost is not None and self.first_lost < WITHIN_FRAMES
                and self.lost_share >= LOST_SHARE and self.box_held)


def _near(box, held) -> bool:
    cx, cy = held[0] + held[2] / 2, held[1] + held[3] / 2
    return (abs(box[0] + box[2] / 2 - cx) < HOLD_SIDES * max(held[2], 8)
            and abs(box[1] + box[3] / 2 - cy) < HOLD_SIDES * max(held[3], 8))


def vanish_trial(tracker, seed: int, split: Split = "eval", settle_frames: int = 10,
                 gone_frames: int = 12) -> VanishTrial:
    """Run one trial with ``tracker`` (a fresh :class:`matrack_rt.Tracker` or anything with its
    ``init`` / ``track``) on the scene of ``seed``."""
    scene = Scene(seed, SceneConfig(backgrounds="procedural", max_distractors=0, max_occluders=0,
                                    leave_probability=0.0), split)
    scene.target.pos = scene.cam.copy()
    frame, box, _ = scene.render()
    tracker.init(frame, box)
    held = tuple(float(v) for v in box)
    for _ in range(settle_frames):
        scene.step()
        frame, box, _ = scene.render()
        held = tracker.track(frame).box
    # a tracker already off a tiny target before it left says nothing about vanishing
    followed = not np.isnan(box).any() and on_target(held, box)
    scene.target.pos = scene.cam + 10_000  # off the canvas: no pixel of it is drawn
    results = [tracker.track(scene.render()[0]) for _ in range(gone_frames)]
    first_lost = next((i for i, r in enumerate(results) if not r.ok), None)
    after = results[first_lost:] if first_lost is not None else []
    lost = [r for r in after if not r.ok]
    return VanishTrial(seed, tuple(round(float(r.score), 4) for r in results), first_lost,
                       len(lost) / len(after) if after else 0.0, all(_near(r.box, held) for r in lost), followed)


def summarize(trials: list[VanishTrial]) -> dict:
    """Over the trials whose target the tracker was following when it left: how many passed, how many
    never said lost, and the median frames until ``ok`` turned False (where it did)."""
    kept = [t for t in trials if t.followed]
    firsts = [t.first_lost for t in kept if t.first_lost is not None]
    return {"trials": len(trials), "followed": len(kept), "passed": sum(t.passed for t in kept),
            "pass_rate": sum(t.passed for t in kept) / max(len(kept), 1),
            "never_lost": sum(t.first_lost is None for t in kept),
            "median_first_lost": float(np.median(firsts)) if firsts else None}
