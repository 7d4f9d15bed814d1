"""Real-appearance training data: cut-outs pasted with exact boxes, the stamp source, and the
Debian-package preparation (on tiny packages made here, so no network is needed)."""

import shutil
import subprocess

import cv2
import numpy as np
import pytest

from matrack_rt.errors import DatasetError
from matrack_rt.train.prepare import is_photographic_cutout, prepare_extra_data, trim_to_alpha
from matrack_rt.train.sources import StampSource, build_source, paste_rgba


def blob(h, w, fill=(40, 160, 220), margin=3, seed=0):
    """An RGBA cut-out: a textured rectangle with a transparent border of ``margin`` px."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 4), np.uint8)
    img[..., :3] = np.clip(np.array(fill) + rng.normal(0, 40, (h, w, 3)), 0, 255)
    img[margin:h - margin, margin:w - margin, 3] = 255
    return img


@pytest.mark.parametrize("x, y, expected", [
    (10, 20, [13, 23, 14, 10]),          # inside: the alpha box, not the image box
    (-5, 0, [0, 3, 12, 10]),             # clipped on the left (5 px of 3..17 fall outside)
    (90, 40, [93, 43, 7, 7]),            # clipped right and bottom (frame 100 x 50)
    (200, 10, None),                     # nowhere in the frame
])
def test_paste_rgba_returns_the_visible_alpha_box(x, y, expected):
    frame = np.zeros((50, 100, 3), np.uint8)
    box = paste_rgba(frame, blob(16, 20), x, y)
    if expected is None:
        assert box is None and not frame.any()
    else:
        np.testing.assert_array_equal(box, expected)
        bx, by, bw, bh = box.astype(int)
        assert frame[by:by + bh, bx:bx + bw].any()
        assert not frame[:, :max(bx - 1, 0)].any()  # nothing pasted left of the box


@pytest.mark.parametrize("img, expected", [
    (blob(100, 80), True),
    (blob(40, 40), False),                                      # too small
    (np.dstack([blob(100, 80)[..., :3], np.full((100, 80), 255, np.uint8)]), False),  # no transparency
    (np.dstack([np.full((100, 80, 3), 90, np.uint8), blob(100, 80)[..., 3]]), False),  # flat colour
    (blob(100, 80)[..., :3], False),                            # no alpha channel
])
def test_photographic_cutout_filter(img, expected):
    assert is_photographic_cutout(img) is expected


def test_trim_to_alpha_removes_the_border_and_caps_the_side():
    out = trim_to_alpha(blob(300, 150, margin=10), max_side=100)
    assert max(out.shape[:2]) == 100 and out[..., 3].min() == 255


@pytest.fixture
def stamp_root(tmp_path):
    (tmp_path / "stamps").mkdir()
    (tmp_path / "backgrounds").mkdir()
    for i in range(3):
        cv2.imwrite(str(tmp_path / "stamps" / f"{i:04d}.png"), blob(60 + 10 * i, 50, seed=i))
        bg = np.random.default_rng(i).integers(0, 255, (240, 320, 3), dtype=np.uint8)
        cv2.imwrite(str(tmp_path / "backgrounds" / f"{i:05d}.jpg"), bg)
    return tmp_path


def test_stamp_source_views_have_boxes_inside_the_frame_and_are_reproducible(stamp_root):
    src = build_source("stamps", str(stamp_root), night_probability=0.5)
    seen_visible = 0
    for seed in range(20):
        views = src.sample(np.random.default_rng(seed))
        again = src.sample(np.random.default_rng(seed))
        assert len(views) == 3
        for (frame, box, visible), (frame2, box2, _) in zip(views, again):
            assert frame.shape == (360, 480, 3) and frame.dtype == np.uint8
            np.testing.assert_array_equal(frame, frame2)
            if visible:
                seen_visible += 1
                assert box[0] >= 0 and box[1] >= 0 and box[0] + box[2] <= 480 and box[1] + box[3] <= 360
                assert 4 <= np.sqrt(box[2] * box[3]) <= 200
            else:
                assert box is not None
            np.testing.assert_array_equal(np.nan_to_num(box), np.nan_to_num(box2))
    assert seen_visible >= 40  # most views show the target


@pytest.mark.parametrize("make, message", [
    (lambda p: None, "not a folder"),
    (lambda p: (p.mkdir(), (p / "stamps").mkdir()), "cut-outs"),
])
def test_stamp_source_bad_root(tmp_path, make, message):
    root = tmp_path / "root"
    make(root)
    with pytest.raises(DatasetError, match=message):
        StampSource(root)


def build_deb(tmp_path, package, files):
    """A minimal .deb holding ``files`` ({path: bytes}) made with dpkg-deb."""
    root = tmp_path / f"{package}-src"
    (root / "DEBIAN").mkdir(parents=True)
    (root / "DEBIAN" / "control").write_text(
        f"Package: {package}\nVersion: 1.0\nArchitecture: all\nMaintainer: t <t@t>\nDescription: t\n")
    for rel, data in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data)
    debs = tmp_path / "debs"
    debs.mkdir(exist_ok=True)
    subprocess.run(["dpkg-deb", "-b", str(root), str(debs / f"{package}_1.0_all.deb")], check=True,
                   capture_output=True)
    return debs


def png(img):
    return cv2.imencode(".png", img)[1].tobytes()


@pytest.mark.skipif(shutil.which("dpkg-deb") is None, reason="needs dpkg-deb")
def test_prepare_extra_data_from_packages(tmp_path):
    stamps = "usr/share/tuxpaint/stamps/animals"
    data = "usr/share/doc/opencv-doc/examples/data"
    photo = np.random.default_rng(0).integers(0, 255, (240, 300, 3), dtype=np.uint8)
    build_deb(tmp_path, "tuxpaint-stamps-default", {
        f"{stamps}/cat.png": png(blob(120, 90)), f"{stamps}/dog.png": png(blob(100, 100, seed=2)),
        f"{stamps}/flat.png": png(np.dstack([np.full((100, 80, 3), 90, np.uint8), blob(100, 80)[..., 3]])),
    })
    debs = build_deb(tmp_path, "opencv-doc", {f"{data}/photo.jpg": cv2.imencode(".jpg", photo)[1].tobytes(),
                                              f"{data}/tiny.png": png(photo[:50, :50]),
                                              f"{data}/vtest.avi": b"the clip's bytes"})
    out = tmp_path / "extra"
    counts = prepare_extra_data(out, debs=debs)
    assert counts == {"stamps": 2, "backgrounds": 1, "videos": 1}  # the fake clip decodes to no background
    assert sorted(p.name for p in (out / "stamps").iterdir()) == ["0000.png", "0001.png"]
    assert (out / "videos" / "vtest.avi").read_bytes() == b"the clip's bytes"  # kept as it came, for pseudo-label
    manifest = (out / "MANIFEST.tsv").read_text().splitlines()
    assert len(manifest) == 5 and "GPL-2.0" in manifest[1] and manifest[-1].startswith("videos/vtest.avi\t")
    assert len(list(tmp_path.glob("extra.part-*"))) == 0
    with pytest.raises(DatasetError, match="not empty"):  # never overwrites prepared data
        prepare_extra_data(out, debs=debs)
    assert (out / "stamps" / "0000.png").is_file()


@pytest.mark.skipif(shutil.which("dpkg-deb") is None, reason="needs dpkg-deb")
def test_prepare_failure_leaves_no_output(tmp_path):
    build_deb(tmp_path, "tuxpaint-stamps-default", {"usr/share/tuxpaint/stamps/a/flat.png": png(blob(30, 30))})
    debs = build_deb(tmp_path, "opencv-doc", {"usr/share/doc/opencv-doc/examples/data/x.jpg": b"junk"})
    with pytest.raises(DatasetError, match="no photographic cut-outs"):
        prepare_extra_data(tmp_path / "extra", debs=debs)
    assert not (tmp_path / "extra").exists() and not list(tmp_path.glob("extra.part-*"))
    with pytest.raises(DatasetError, match=r"no tuxpaint-stamps-default_\*\.deb in .*nothing"):
        prepare_extra_data(tmp_path / "extra2", debs=tmp_path / "nothing")


@pytest.mark.parametrize("earlier_moves", [0, 2])
@pytest.mark.parametrize("near", [(1.0, 1.5), (2.0, 2.5)])
def test_look_alike_lands_beside_the_target(earlier_moves, near):
    from matrack_rt.synth import TRAIN_SEEDS, Scene, SceneConfig
    from matrack_rt.train.sources import place_look_alike_beside

    rng = np.random.default_rng(earlier_moves)
    scene = Scene(TRAIN_SEEDS.start + 7, SceneConfig(max_distractors=0), "train")
    template = scene.target
    for _ in range(earlier_moves):
        place_look_alike_beside(scene, rng, near=(5.0, 6.0))  # adds one (first call), then moves it far
    before = len(scene.distractors)
    place_look_alike_beside(scene, rng, near=near)
    assert len(scene.distractors) == max(before, 1)
    side = float(np.sqrt(np.prod(template.base_size * template.scale)))
    dists = [np.linalg.norm(d.pos - template.pos) / side for d in scene.distractors]
    assert any(near[0] - 1e-9 <= dd <= near[1] + 1e-9 for dd in dists)
    assert all(d.mask.shape == template.mask.shape for d in scene.distractors)


@pytest.mark.parametrize("probability", [-0.1, 1.5])
def test_synthetic_source_rejects_a_bad_look_alike_probability(probability):
    with pytest.raises(DatasetError, match="look_alike_probability"):
        build_source("synthetic", look_alike_probability=probability)


@pytest.mark.parametrize("near", [(1.5, 1.0), (-0.5, 1.0), (1.0,), "close", (True, 2.0)])
def test_synthetic_source_rejects_a_bad_look_alike_distance(near):
    with pytest.raises(DatasetError, match="look_alike_near"):
        build_source("synthetic", look_alike_probability=0.5, look_alike_near=near)


def test_synthetic_source_places_the_look_alike_at_the_configured_distance(monkeypatch):
    import matrack_rt.train.sources as sources

    seen = []
    monkeypatch.setattr(sources, "place_look_alike_beside", lambda scene, rng, near: seen.append(near))
    build_source("synthetic", look_alike_probability=1.0, look_alike_near=[0.5, 1.5]).sample(np.random.default_rng(0))
    assert seen == [(0.5, 1.5)]


def test_synthetic_source_with_look_alikes_gives_three_views():
    src = build_source("synthetic", look_alike_probability=1.0)
    views = src.sample(np.random.default_rng(3))
    assert len(views) == 3
    assert all(f.shape == (240, 320, 3) and f.dtype == np.uint8 for f, _, _ in views)
    assert views[0][2] and np.isfinite(views[0][1]).all()


@pytest.mark.parametrize("offset, origin, expected", [
    # a look-alike at the view's centre, none cut from the background: the frame centre
    ((0.0, 0.0), None, [(160.0, 120.0)]),
    # a look-alike 40 px right of the centre, and the background patch the target came from
    ((40.0, 0.0), (100.0, 80.0, 20.0, 10.0), [(200.0, 120.0), "origin"]),
    # a look-alike far outside the view: nothing to centre a crop on
    ((5000.0, 0.0), None, []),
])
def test_decoy_centres_are_the_look_alikes_and_the_camouflage_patch_in_view(offset, origin, expected):
    from matrack_rt.synth import TRAIN_SEEDS, Scene, SceneConfig, make_look_alike

    scene = Scene(TRAIN_SEEDS.start + 3, SceneConfig(width=320, height=240, max_distractors=0), "train")
    scene.zoom = 1.0
    d = make_look_alike(np.random.default_rng(0), scene.target, scene.cam, np.zeros(2), 0.0)
    d.pos = scene.cam + np.array(offset)
    scene.distractors = [d]
    scene.target.origin = None if origin is None else np.array(origin)
    m = scene.view_transform()
    want = [m[:, :2] @ (np.array(origin[:2]) + np.array(origin[2:]) / 2) + m[:, 2] if e == "origin" else np.array(e)
            for e in expected]
    want = [p for p in want if 0 <= p[0] < 320 and 0 <= p[1] < 240]
    got = scene.decoy_centres()
    assert len(got) == len(want)
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, atol=1e-9)


def test_a_target_cut_from_the_background_remembers_where():
    from matrack_rt.synth import make_target

    canvas = np.random.default_rng(1).integers(0, 255, (200, 300, 3), dtype=np.uint8)
    origins = [make_target(np.random.default_rng(s), canvas, 8, 40).origin for s in range(20)]
    cut = [o for o in origins if o is not None]
    assert 0 < len(cut) < 20  # about half the targets take their texture from the canvas
    for x, y, w, h in cut:
        assert 0 <= x and 0 <= y and x + w <= 300 and y + h <= 200 and w >= 16 and h >= 16


@pytest.mark.parametrize("probability, has_decoy", [(0.0, False), (1.0, True)])
def test_synthetic_source_search_view_names_a_decoy_when_asked(probability, has_decoy):
    src = build_source("synthetic", look_alike_probability=1.0, decoy_probability=probability)
    views = [src.sample(np.random.default_rng(s)) for s in range(4)]
    assert all(len(v[0]) == 3 and len(v[1]) == 3 for v in views)  # templates never carry one
    assert any(len(v[2]) == 4 for v in views) == has_decoy  # a look-alike is always placed, so one is in view
    for v in views:
        if len(v[2]) == 4:
            x, y = v[2][3]
            assert 0 <= x < 320 and 0 <= y < 240


@pytest.mark.parametrize("probability", [-0.1, 1.5, True])
def test_synthetic_source_rejects_a_bad_decoy_probability(probability):
    with pytest.raises(DatasetError, match="decoy_probability"):
        build_source("synthetic", decoy_probability=probability)


@pytest.mark.parametrize("target_xy, visible", [
    ((150.0, 150.0), False),  # far from the decoy: the crop on the decoy shows no target
    ((66.0, 60.0), True),     # beside it (6 px; the region is 20 px): the crop holds the target, the label
])
def test_negative_crops_centre_on_the_decoy(target_xy, visible):
    from matrack_rt.config import get_config
    from matrack_rt.train.data import JitterConfig, make_sample

    cfg = get_config("edge").replace(search_min_side=16)
    jit = JitterConfig(search_scale=0, search_center=0, flip_probability=0, blur_probability=0, color_jitter=0,
                       negative_probability=1.0)
    frame = np.zeros((200, 200, 3), np.uint8)
    frame[58:63, 58:63] = 255  # the decoy: a bright 5 px square centred at (60, 60)
    box = np.array([target_xy[0] - 2.5, target_xy[1] - 2.5, 5.0, 5.0])
    s = make_sample([(frame, box, True)] * 2 + [(frame, box, True, np.array([60.0, 60.0]))], cfg, jit,
                    np.random.default_rng(0))
    search = s["search"].numpy()
    c = cfg.search_size // 2
    assert search[c - 1:c + 1, c - 1:c + 1].min() > 200  # the decoy sits at the crop's centre
    assert bool(s["visible"]) == visible


@pytest.mark.parametrize("decoy_probability, distractor_probability, decoys", [
    (0.0, 1.0, False),  # off: three plain views, the same stream as before the option
    (1.0, 0.0, False),  # no distractor in the scene: nothing to name
    (1.0, 1.0, True),   # every search view names one of its distractors' centres
])
def test_stamp_source_names_a_distractor_as_the_decoy(stamp_root, decoy_probability, distractor_probability, decoys):
    plain = build_source("stamps", str(stamp_root), distractor_probability=distractor_probability)
    src = build_source("stamps", str(stamp_root), distractor_probability=distractor_probability,
                       decoy_probability=decoy_probability)
    for seed in range(6):
        views, before = src.sample(np.random.default_rng(seed)), plain.sample(np.random.default_rng(seed))
        assert [len(v) for v in views] == [3, 3, 4 if decoys else 3]
        for v, b in zip(views, before):  # the frames do not depend on the option
            np.testing.assert_array_equal(v[0], b[0])
        if decoys:
            x, y = views[2][3]
            assert 0 <= x <= 480 and 0 <= y <= 360


def test_stamp_source_rejects_a_bad_decoy_probability(stamp_root):
    with pytest.raises(DatasetError, match="decoy_probability"):
        build_source("stamps", str(stamp_root), decoy_probability=2.0)


def _one_otb_sequence(root):
    """A two-frame OTB folder: the least a sequence source accepts."""
    seq = root / "seqs" / "Tiny"
    (seq / "img").mkdir(parents=True)
    for i in (1, 2):
        cv2.imwrite(str(seq / "img" / f"{i:04d}.jpg"), np.full((24, 32, 3), 90, np.uint8))
    (seq / "groundtruth_rect.txt").write_text("5,6,10,12\n5,6,10,12\n")
    return root / "seqs"


@pytest.mark.parametrize("kind, option, value", [
    ("stamps", "night_probability", 1.5),
    ("stamps", "distractor_probability", -0.2),
    ("stamps", "night_probability", "0.5"),      # a quoted number in the TOML is refused, not compared
    ("still", "night_probability", True),
    ("otb", "night_probability", 2.0),
])
def test_every_source_probability_is_checked_where_it_enters(kind, option, value, stamp_root, tmp_path):
    root = {"stamps": str(stamp_root), "still": None, "otb": str(_one_otb_sequence(tmp_path))}[kind]
    with pytest.raises(DatasetError, match=option):
        build_source(kind, root, **{option: value})


def _moving_sequence(tmp_path, n: int = 12, step: float = 4.0):
    """Frames on disk and a box moving ``step`` px right per frame, so an earlier box names its frame."""
    from matrack_rt.eval.datasets import Sequence

    frames = []
    for i in range(n):
        f = tmp_path / f"{i:04d}.jpg"
        cv2.imwrite(str(f), np.full((60, 80, 3), 90, np.uint8))
        frames.append(str(f))
    gt = np.array([[5 + step * i, 20, 10, 10] for i in range(n)], np.float64)
    return Sequence("moving", frames, gt, np.ones(n, bool))


@pytest.mark.parametrize("probability, max_gap", [(0.0, 3), (1.0, 1), (1.0, 3)])
def test_sequence_source_names_a_box_up_to_max_gap_frames_from_the_search_frame(tmp_path, probability, max_gap):
    from matrack_rt.train.sources import SequenceSource

    seq = _moving_sequence(tmp_path)
    src = SequenceSource([seq], max_gap=4, tracked_probability=probability, tracked_max_gap=max_gap)
    plain = SequenceSource([seq], max_gap=4)
    for seed in range(8):
        views, before = src.sample(np.random.default_rng(seed)), plain.sample(np.random.default_rng(seed))
        for v, b in zip(views, before):  # the views do not depend on the option (drawn after them)
            np.testing.assert_array_equal(v[1], b[1])
        if not probability:
            assert [len(v) for v in views] == [3, 3, 3]
            continue
        assert len(views[2]) == 5 and views[2][3] is None  # no decoy from real sequences
        frames_apart = abs(views[2][4][0] - views[2][1][0]) / 4.0
        assert 1 <= frames_apart <= max_gap


@pytest.mark.parametrize("option, value", [("tracked_probability", 1.5), ("tracked_max_gap", 0),
                                           ("tracked_max_gap", 2.0)])
def test_sequence_source_rejects_bad_tracked_options(tmp_path, option, value):
    from matrack_rt.train.sources import SequenceSource

    with pytest.raises(DatasetError, match=option):
        SequenceSource([_moving_sequence(tmp_path, 3)], **{option: value})


@pytest.mark.parametrize("decoy_probability", [0.0, 1.0])
def test_synthetic_source_names_the_box_of_the_frame_before_the_search_frame(decoy_probability):
    src = build_source("synthetic", look_alike_probability=1.0, decoy_probability=decoy_probability,
                       tracked_probability=1.0)
    named = decoys = 0
    for seed in range(6):
        views = src.sample(np.random.default_rng(seed))
        if len(views[2]) < 5:  # the target was hidden the frame before: nothing to name
            continue
        named += 1
        box, previous = views[2][1], views[2][4]
        decoys += views[2][3] is not None  # kept beside the box (a decoy in view, when asked for)
        # one frame of motion (a few px at the synthetic speeds), not a jump across the frame
        assert np.abs((previous[:2] + previous[2:] / 2) - (box[:2] + box[2:] / 2)).max() < 25
    assert named >= 3
    assert (decoys > 0) == bool(decoy_probability)


@pytest.mark.parametrize("previous_xy, negative", [
    ((40.0, 40.0), False),  # a tracked crop: centred on the earlier box
    ((40.0, 40.0), True),   # a target-absent crop wins: centred on the decoy
])
def test_tracked_crops_centre_on_the_previous_box(previous_xy, negative):
    from matrack_rt.config import get_config
    from matrack_rt.train.data import JitterConfig, make_sample

    cfg = get_config("edge").replace(search_min_side=16)
    jit = JitterConfig(search_scale=0, search_center=0, flip_probability=0, blur_probability=0, color_jitter=0,
                       negative_probability=1.0 if negative else 0.0)
    frame = np.zeros((200, 200, 3), np.uint8)
    frame[38:43, 38:43] = 255   # something bright at the previous place (40, 40)
    frame[118:123, 118:123] = 128  # the decoy at (120, 120)
    box = np.array([42.5, 37.5, 5.0, 5.0])  # the target now, 5 px right of its previous place (region: 20 px)
    previous = np.array([previous_xy[0] - 2.5, previous_xy[1] - 2.5, 5.0, 5.0])
    s = make_sample([(frame, box, True)] * 2 + [(frame, box, True, np.array([120.0, 120.0]), previous)], cfg, jit,
                    np.random.default_rng(0))
    search = s["search"].numpy()
    c = cfg.search_size // 2
    centre = search[c - 2:c + 2, c - 2:c + 2].mean()
    if negative:
        assert 100 < centre < 160  # the decoy
    else:
        assert centre > 200  # the previous place, with at most the small tracked jitter
        cx = float(s["box"][0])
        assert 0.5 < cx < 1.0 and bool(s["visible"])  # the target lies right of the centre, labelled there
