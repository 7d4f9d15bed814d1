from types import SimpleNamespace

import pytest

from matrack_rt.eval.vanish import TEST_SCENE_SEED, VanishTrial, summarize, vanish_trial


class ReplayTracker:
    """Answers ok on the settle frames, then replays (ok, centre shift in target sides) per frame."""

    def __init__(self, gone, settle=10):
        self.script = [(True, 0.0)] * settle + list(gone)
        self.box = None

    def init(self, frame, box):
        assert frame.ndim == 3 and frame.dtype.name == "uint8"
        self.box = tuple(float(v) for v in box)
        self.calls = 0

    def track(self, frame):
        ok, shift = self.script[min(self.calls, len(self.script) - 1)]
        self.calls += 1
        x, y, w, h = self.box
        return SimpleNamespace(ok=ok, score=0.9 if ok else 0.02, box=(x + shift * max(w, 8), y, w, h))


LOST, OK = (False, 0.0), (True, 0.0)
CASES = [  # gone-frame script, first_lost, passed
    ([LOST] * 12, 0, True),
    ([OK] * 4 + [LOST] * 8, 4, True),
    ([OK] * 5 + [LOST] * 7, 5, False),  # too late
    ([OK] * 12, None, False),  # never says lost
    ([LOST, OK] * 6, 0, False),  # flickers: half the frames from then on are ok
    ([LOST] * 11 + [OK], 0, True),  # 11 of 12 lost is above the share
    ([LOST] * 6 + [(False, 4.0)] * 6, 0, False),  # a lost frame's box jumped 4 sides away
    ([(False, 2.0)] * 12, 0, True),  # 2 sides away is still held
]


@pytest.mark.parametrize("gone, first_lost, passed", CASES)
def test_vanish_trial_reads_when_ok_turns_false_and_where_the_box_stays(gone, first_lost, passed):
    trial = vanish_trial(ReplayTracker(gone), TEST_SCENE_SEED)
    assert (trial.first_lost, trial.passed) == (first_lost, passed)
    assert len(trial.scores) == 12


def test_vanish_summary_counts_passes_and_never_lost_over_followed_targets():
    trials = [VanishTrial(1, (), 0, 1.0, True), VanishTrial(2, (), 3, 1.0, True), VanishTrial(3, (), None, 0.0, True),
              VanishTrial(4, (), 7, 1.0, True), VanishTrial(5, (), None, 0.0, True, followed=False),
              VanishTrial(6, (), 0, 1.0, True, followed=False)]
    s = summarize(trials)
    assert (s["trials"], s["followed"], s["passed"], s["never_lost"], s["median_first_lost"]) == (6, 4, 2, 1, 3.0)
    assert s["pass_rate"] == 0.5


@pytest.mark.parametrize("drift, followed", [(0.0, True), (0.5, True), (3.0, False)])  # in target sides
def test_vanish_trial_says_whether_the_tracker_was_on_the_target_when_it_left(drift, followed, monkeypatch):
    import matrack_rt.eval.vanish as vanish

    truths, render = [], vanish.Scene.render

    def recording_render(self, *args, **kwargs):
        out = render(self, *args, **kwargs)
        truths.append(tuple(out[1]))
        return out

    monkeypatch.setattr(vanish.Scene, "render", recording_render)

    class Drifting(ReplayTracker):  # on the settle frames: the scene's target, off by ``drift`` sides
        def track(self, frame):
            r = super().track(frame)
            if self.calls <= 10:
                x, y, w, h = truths[-1]
                r.box = (x + drift * max(w, h), y, w, h)
            return r

    assert vanish_trial(Drifting([LOST] * 12), TEST_SCENE_SEED).followed is followed


def test_vanish_trial_refuses_a_training_seed():
    from matrack_rt.errors import ConfigError

    with pytest.raises(ConfigError, match="not a eval seed"):
        vanish_trial(ReplayTracker([LOST] * 12), 5)
