import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from matrack_rt.config import get_config  # noqa: E402
from matrack_rt.errors import ConfigError  # noqa: E402
from matrack_rt.model import MATrack, load_checkpoint, read_checkpoint, save_checkpoint  # noqa: E402
from matrack_rt.train import TrainConfig, train  # noqa: E402
from matrack_rt.train.losses import gaussian_target, presence_loss, score_ce, score_distill_kl, siou_loss  # noqa: E402
from matrack_rt.train.trainer import cpu_flags, load_teacher, stage1_loss, use_bf16  # noqa: E402

TINY_MODEL = {"search_size": 64, "template_size": 32, "embed_dim": 32, "depth": 2, "num_heads": 2,
              "mhb_heads": 2, "aktg_hidden": 8, "head_channels": [16, 8, 8, 8], "ntc_dim": 16}


def tiny_config(out, **over):
    d = {"name": "smoke", "model": "edge_patch", "model_overrides": TINY_MODEL, "out_dir": str(out), "steps": 25,
         "batch_size": 8, "lr": 1e-3, "num_workers": 0, "log_every": 1, "checkpoint_every": 10,
         "l1_weight": 5.0, "threads": 1, "sources": [{"kind": "synthetic", "weight": 1.0,
                                                      "options": {"width": 160, "height": 120}}],
         "ntc": {"steps": 3, "batch_size": 8}}
    d.update(over)
    return TrainConfig.from_dict(d)


def read_log(out):
    return [json.loads(line) for line in (Path(out) / "log.jsonl").read_text().splitlines()]


def test_training_smoke_loss_falls_and_both_stages_run(tmp_path):
    final = train(tiny_config(tmp_path))
    log = read_log(tmp_path)
    s1 = [r["loss"] for r in log if r["stage"] == 1]
    assert len(s1) == 25
    assert sum(s1[-5:]) / 5 < 0.8 * sum(s1[:5]) / 5
    assert [r["step"] for r in log if r["stage"] == 2] == [1, 2, 3]
    model = load_checkpoint(final)
    assert not model.training and model.config.search_size == 64


def test_snapshots_are_kept_and_their_average_resumes_into_the_ntc_stage(tmp_path):
    from matrack_rt.train.trainer import average_checkpoints

    run = tmp_path / "run"
    train(tiny_config(run, steps=12, snapshot_every=4, ntc={"steps": 0}))
    snaps = sorted(run.glob("snap_*.pt"), key=lambda p: int(p.stem.split("_")[1]))
    assert [p.name for p in snaps] == ["snap_4.pt", "snap_8.pt", "snap_12.pt"]
    cks = [read_checkpoint(p) for p in snaps]
    assert [(c["stage"], c["step"]) for c in cks] == [(1, 4), (1, 8), (1, 12)]
    key = next(k for k, v in cks[0]["state_dict"].items() if v.is_floating_point() and v.numel() > 1)
    assert not torch.equal(cks[0]["state_dict"][key], cks[2]["state_dict"][key])  # the weights moved between them
    avg = average_checkpoints(snaps, tmp_path / "swa.pt")
    ck = read_checkpoint(avg)
    expected = torch.stack([c["state_dict"][key].float() for c in cks]).mean(0)
    assert torch.allclose(ck["state_dict"][key].float(), expected, atol=2e-3)
    assert (ck["stage"], ck["step"]) == (1, 12)  # the last snapshot's point: stage 1 is done at steps = 12
    end = read_checkpoint(run / "stage1.pt")  # the end of stage 1 carries the same point, so it can be averaged last
    assert (end["stage"], end["step"]) == (1, 12) and torch.equal(end["state_dict"][key].half(), cks[2]["state_dict"][key])
    ntc_only = tmp_path / "ntc"
    train(tiny_config(ntc_only, steps=12, resume_from=str(avg), ntc={"steps": 2, "batch_size": 8}))
    log = read_log(ntc_only)
    assert [r["stage"] for r in log] == [2, 2] and (ntc_only / "final.pt").is_file()


def test_tail_average_in_the_run_is_what_the_stage_trains_the_ntc_on(tmp_path):
    from matrack_rt.train.trainer import average_checkpoints

    run = tmp_path / "run"
    final = train(tiny_config(run, steps=14, snapshot_every=4, tail_average_from=5, lr_cycle_steps=4,
                              lr_cycle_low_steps=1, ntc={"steps": 2, "batch_size": 8}))
    log = read_log(run)
    lr = {r["step"]: r["lr"] for r in log if r["stage"] == 1 and "lr" in r}
    assert [lr[s] for s in (3, 4, 5, 8, 9)] == pytest.approx([1e-3, 1e-4, 1e-3, 1e-4, 1e-3])  # each snapshot ends low
    assert [r["tail_average"] for r in log if "tail_average" in r] == [[8, 12, 14]]  # 4 is before the tail; 14 the end
    snaps = [run / f"snap_{s}.pt" for s in (8, 12, 14)]
    by_hand = read_checkpoint(average_checkpoints(snaps, tmp_path / "swa.pt"))
    end, result = read_checkpoint(snaps[-1])["state_dict"], read_checkpoint(run / "stage1.pt")["state_dict"]
    key = next(k for k, v in end.items() if v.is_floating_point() and v.numel() > 1 and not k.startswith("ntc."))
    assert not torch.allclose(end[key].float(), by_hand["state_dict"][key].float())  # the average is not the end point
    assert torch.allclose(result[key].float(), by_hand["state_dict"][key].float(), atol=1e-3)
    frozen = load_checkpoint(final).state_dict()  # the NTC stage changed nothing but the NTC
    assert torch.allclose(frozen[key].float(), by_hand["state_dict"][key].float(), atol=1e-3)
    assert [r["step"] for r in log if r["stage"] == 2] == [1, 2]


def test_tail_average_refuses_a_run_whose_snapshots_are_gone(tmp_path):
    cfg = tiny_config(tmp_path, steps=12, snapshot_every=4, tail_average_from=4, ntc={"steps": 0})
    train(cfg, max_steps=9)
    (tmp_path / "snap_4.pt").unlink()
    with pytest.raises(ConfigError, match=r"snapshots \['snap_4.pt'\] are not in"):
        train(cfg)  # refused on resume, before any step, not at the end of the stage
    assert read_checkpoint(tmp_path / "last.pt")["step"] == 9  # nothing overwritten


@pytest.mark.parametrize("start, every, end, expected", [(5, 4, 12, [8, 12]), (4, 4, 12, [4, 8, 12]),
                                                         (76000, 300, 77300, [76200, 76500, 76800, 77100]),
                                                         (13, 4, 12, [])])
def test_tail_snapshot_steps(start, every, end, expected):
    from matrack_rt.train.trainer import tail_snapshot_steps

    assert tail_snapshot_steps(start, every, end) == expected


def test_no_snapshots_by_default(tmp_path):
    train(tiny_config(tmp_path, steps=4, ntc={"steps": 0}))
    assert not list(tmp_path.glob("snap_*.pt"))


def test_resume_continues_from_the_checkpoint(tmp_path):
    cfg = tiny_config(tmp_path, steps=12, ntc={"steps": 0})
    train(cfg, max_steps=10)  # killed after 10 steps (checkpoint at 10)
    assert read_checkpoint(tmp_path / "last.pt")["step"] == 10
    train(cfg)
    steps = [r["step"] for r in read_log(tmp_path) if r["stage"] == 1]
    assert steps[-2:] == [11, 12] and (tmp_path / "final.pt").is_file()


@pytest.mark.parametrize("bad, message", [({"steps": -1}, "steps"), ({"sources": []}, "sources"),
                                          ({"lerning_rate": 1}, "unknown"), ({"model": "huge"}, "unknown configuration"),
                                          ({"presence_weight": -1.0}, "presence_weight must be a finite number >= 0"),
                                          ({"presence_weight": float("nan")}, "presence_weight"),
                                          ({"ce_weight": True}, "ce_weight"),
                                          ({"checkpoint_every": 0}, "checkpoint_every >= 1"),
                                          ({"snapshot_every": -1}, "snapshot_every >= 0"),
                                          ({"tail_average_from": 10}, "needs snapshot_every >= 1"),
                                          ({"tail_average_from": 21, "snapshot_every": 5}, "before steps"),
                                          ({"tail_average_from": 20, "steps": 20, "snapshot_every": 5}, "two points"),
                                          ({"tail_average_from": -5, "snapshot_every": 5}, "tail_average_from = -5"),
                                          ({"lr_cycle_steps": 10}, "0 < lr_cycle_low_steps < lr_cycle_steps"),
                                          ({"lr_cycle_steps": 10, "lr_cycle_low_steps": 10}, "lr_cycle_low_steps"),
                                          ({"lr_cycle_low_steps": 3}, "lr_cycle_low_steps")])
def test_bad_training_config(tmp_path, bad, message):
    with pytest.raises(ConfigError, match=message):
        tiny_config(tmp_path, **bad)


def test_siou_is_zero_for_identical_boxes_and_grows_with_distance():
    t = torch.tensor([[0.5, 0.5, 0.2, 0.3]])
    assert float(siou_loss(t, t)) == pytest.approx(0.0, abs=1e-5)
    near, far = torch.tensor([[0.52, 0.5, 0.2, 0.3]]), torch.tensor([[0.7, 0.6, 0.2, 0.3]])
    assert 0 < float(siou_loss(near, t)) < float(siou_loss(far, t))


def test_gaussian_target_peaks_at_the_centre_cell():
    g = gaussian_target(torch.tensor([[0.3, 0.8, 0.1, 0.1]]), 8).reshape(8, 8)
    assert float(g.sum()) == pytest.approx(1.0)
    iy, ix = divmod(int(g.argmax()), 8)
    assert (iy, ix) == (6, 2)


def _logits_with(f, cells):
    """(1, 1, f, f) logits of -4 everywhere but the given {(iy, ix): value} cells."""
    x = torch.full((1, 1, f, f), -4.0)
    for (iy, ix), v in cells.items():
        x[0, 0, iy, ix] = v
    return x


@pytest.mark.parametrize("cells, box, visible, expected", [
    # visible: BCE(logit at the true centre cell (iy 2, ix 1), 1) = softplus(-logit)
    ({(2, 1): 3.0}, [0.3, 0.6, 0.1, 0.1], 1.0, float(torch.nn.functional.softplus(torch.tensor(-3.0)))),
    ({(2, 1): -1.0, (0, 0): 5.0}, [0.3, 0.6, 0.1, 0.1], 1.0, float(torch.nn.functional.softplus(torch.tensor(1.0)))),
    # absent: BCE(highest logit anywhere, 0) = softplus(max)
    ({(3, 3): 2.0}, [0.0, 0.0, 0.0, 0.0], 0.0, float(torch.nn.functional.softplus(torch.tensor(2.0)))),
    ({}, [0.0, 0.0, 0.0, 0.0], 0.0, float(torch.nn.functional.softplus(torch.tensor(-4.0)))),
])
def test_presence_loss_reads_the_centre_cell_or_the_peak(cells, box, visible, expected):
    got = presence_loss(_logits_with(4, cells), torch.tensor([box]), torch.tensor([visible]))
    assert float(got) == pytest.approx(expected, rel=1e-5)


def test_softmax_ce_is_blind_to_the_score_level_and_the_presence_term_is_not():
    """Why presence_weight exists: adding a constant to every logit leaves the paper's CE unchanged, but
    moves the sigmoid score the lost threshold reads; the presence term penalizes a high score without target."""
    logits = torch.randn(2, 1, 6, 6)
    box, vis = torch.tensor([[0.5, 0.5, 0.2, 0.2], [0.0, 0.0, 0.0, 0.0]]), torch.tensor([1.0, 0.0])
    target = gaussian_target(box.clamp(0, 1), 6)
    assert torch.allclose(score_ce(logits, target), score_ce(logits + 5.0, target), atol=1e-4)
    out = lambda lg: {"score_logits": lg, "score_map": torch.sigmoid(lg), "size_map": torch.full((2, 2, 6, 6), 0.2),  # noqa: E731
                      "offset_map": torch.full((2, 2, 6, 6), 0.5)}
    batch = {"box": box, "visible": vis}
    plain, with_presence = tiny_config("unused"), tiny_config("unused", presence_weight=1.0)
    base, parts = stage1_loss(out(logits), batch, plain)
    assert "presence" not in parts
    assert float(stage1_loss(out(logits + 5.0), batch, plain)[0]) == pytest.approx(float(base), rel=1e-4)
    low, parts = stage1_loss(out(logits - 3.0), batch, with_presence)
    high, _ = stage1_loss(out(logits + 3.0), batch, with_presence)
    assert parts["presence"] == pytest.approx(float(presence_loss(logits - 3.0, box, vis)))
    assert float(low) != pytest.approx(float(high), rel=1e-3)  # the level now counts


def test_training_with_the_presence_term_runs_and_logs_it(tmp_path):
    cfg = tiny_config(tmp_path, steps=4, presence_weight=1.0, ntc={"steps": 0},
                      jitter={"negative_probability": 0.5})
    train(cfg)
    log = [r for r in read_log(tmp_path) if r["stage"] == 1]
    assert len(log) == 4 and all(r["presence"] > 0 for r in log)


LN3 = 1.0986122886681098


@pytest.mark.parametrize("student, teacher, temperature, expected", [
    ([0.0, 0.0], [0.0, 0.0], 1.0, 0.0),
    ([1.0, -2.0], [4.0, 1.0], 1.0, 0.0),            # the same softmax: a constant added to every logit
    ([0.0, 0.0], [LN3, 0.0], 1.0, 0.1308121),       # 0.75 ln 1.5 + 0.25 ln 0.5
    ([LN3, 0.0], [0.0, 0.0], 1.0, 0.1438410),       # KL is not symmetric: teacher || student
    ([0.0, 0.0], [LN3, 0.0], 2.0, 0.1453632),       # softer teacher [0.634, 0.366], times T^2 = 4
])
def test_score_distill_kl_table(student, teacher, temperature, expected):
    s, t = torch.tensor([student]).view(1, 1, 1, 2), torch.tensor([teacher]).view(1, 1, 1, 2)
    assert score_distill_kl(s, t, temperature).item() == pytest.approx(expected, abs=1e-6)


@pytest.mark.parametrize("bad, message", [
    ({"teacher": ""}, "teacher must be a checkpoint path"), ({"score_weight": -1.0}, "score_weight"),
    ({"box_weight": float("nan")}, "box_weight"), ({"temperature": 0.0}, "temperature must be > 0"),
    ({"score_weight": True}, "score_weight"),
    ({"teacher": []}, "list of distinct ones"), ({"teacher": ["a.pt", "a.pt"]}, "list of distinct ones"),
    ({"teacher": ["a.pt", ""]}, "list of distinct ones"), ({"teacher": ["a.pt", 3]}, "list of distinct ones"),
])
def test_bad_distill_config(tmp_path, bad, message):
    with pytest.raises(ConfigError, match=message):
        tiny_config(tmp_path, distill={"teacher": "t.pt", **bad})


def _tiny_teacher(path, seed=123, **over):
    torch.manual_seed(seed)
    save_checkpoint(path, MATrack(get_config("edge_patch").replace(**{**TINY_MODEL, **over})))
    return str(path)


@pytest.mark.parametrize("over, message", [({"search_size": 48}, "search_size 48 \\(student 64\\)"),
                                           ({"template_factor": 2.5}, "template_factor 2.5 \\(student 2.0\\)")])
def test_a_teacher_with_other_crops_is_refused_before_any_step(tmp_path, over, message):
    cfg = tiny_config(tmp_path / "run", steps=2, ntc={"steps": 0},
                      distill={"teacher": _tiny_teacher(tmp_path / "t.pt", **over)})
    with pytest.raises(ConfigError, match=message):
        load_teacher(cfg.distill, get_config("edge_patch").replace(**TINY_MODEL))
    with pytest.raises(ConfigError, match="takes other crops"):
        train(cfg)
    assert not (tmp_path / "run" / "last.pt").exists()


def test_an_ensemble_of_teachers_averages_their_maps(tmp_path):
    from matrack_rt.train.trainer import TeacherEnsemble

    student = get_config("edge_patch").replace(**TINY_MODEL)
    paths = [_tiny_teacher(tmp_path / "a.pt", seed=1), _tiny_teacher(tmp_path / "b.pt", seed=2)]
    cfg = tiny_config(tmp_path / "run", distill={"teacher": paths})
    assert cfg.distill.teacher == tuple(paths) and cfg.distill.teachers == tuple(paths)
    ens = load_teacher(cfg.distill, student)
    assert isinstance(ens, TeacherEnsemble) and len(ens.members) == 2 and not ens.training
    assert not any(p.requires_grad for p in ens.parameters())
    g = torch.Generator().manual_seed(7)  # fresh random crops
    crops = [torch.randint(0, 256, (2, n, n, 3), generator=g, dtype=torch.uint8) for n in (32, 32, 64)]
    with torch.no_grad():
        mean = ens.predict(*crops)
        each = [load_checkpoint(p).predict(*crops) for p in paths]
    for key in ("score_logits", "size_map", "offset_map"):
        torch.testing.assert_close(mean[key], (each[0][key] + each[1][key]) / 2)
        assert not torch.allclose(each[0][key], each[1][key])  # two different teachers: the mean is not either
    single = load_teacher(tiny_config(tmp_path / "one", distill={"teacher": paths[0]}).distill, student)
    assert isinstance(single, MATrack)  # one path: the teacher itself, as before lists were read
    odd = _tiny_teacher(tmp_path / "c.pt", search_size=48)
    with pytest.raises(ConfigError, match="c.pt takes other crops"):  # every member is checked, by name
        load_teacher(tiny_config(tmp_path / "odd", distill={"teacher": [paths[0], odd]}).distill, student)


def test_a_wider_teacher_crop_padded_with_zeros_is_the_crop_past_the_frame_edge():
    # the geometry PaddedTeacher relies on: a student region whose bottom-right corner is the frame's, widened by a
    # cell at the same px per target side, crops the student's pixels and then zeros (the padded crop, exactly)
    import numpy as np

    from matrack_rt.geometry import CropInfo, crop

    rng = np.random.default_rng(11)
    frame = rng.integers(0, 256, (96, 128, 3), dtype=np.uint8)
    side = 80.0  # frame px of the student's 64 px crop: 1.25 frame px a crop px
    student = crop(frame, CropInfo(x0=128 - side, y0=96 - side, scale=64 / side, out_size=64))
    wider = crop(frame, CropInfo(x0=128 - side, y0=96 - side, scale=64 / side, out_size=80))
    padded = np.zeros_like(wider)
    padded[:64, :64] = student
    assert student.any() and np.array_equal(wider, padded)


@pytest.mark.parametrize("search_size, search_factor, pad", [(80, 5.0, (0, 16)), (96, 6.0, (16, 16))])
def test_a_wider_teacher_is_read_on_the_students_cells(tmp_path, search_size, search_factor, pad):
    from matrack_rt.train.losses import boxes_at_center
    from matrack_rt.train.trainer import PaddedTeacher

    student = get_config("edge_patch").replace(**TINY_MODEL)  # 64 px at factor 4: 16 px a target side, 4 x 4 cells
    path = _tiny_teacher(tmp_path / "wide.pt", search_size=search_size, search_factor=search_factor)
    wrapped = load_teacher(tiny_config(tmp_path / "run", distill={"teacher": path}).distill, student)
    assert isinstance(wrapped, PaddedTeacher) and wrapped.pad_px == pad and not wrapped.training
    g = torch.Generator().manual_seed(5)  # fresh random crops
    crops = [torch.randint(0, 256, (3, n, n, 3), generator=g, dtype=torch.uint8) for n in (32, 32, 64)]
    teacher = load_checkpoint(path)
    lo, hi = pad
    padded = torch.zeros(3, search_size, search_size, 3, dtype=torch.uint8)
    padded[:, lo:lo + 64, lo:lo + 64] = crops[2]
    with torch.no_grad():
        mine = wrapped.predict(*crops)
        theirs = teacher.predict(crops[0], crops[1], padded)
    c = lo // 16
    for key in ("score_logits", "size_map", "offset_map"):
        assert mine[key].shape[-2:] == (4, 4)
    torch.testing.assert_close(mine["score_logits"], theirs["score_logits"][..., c:c + 4, c:c + 4])
    # a box read in the student's crop is the teacher's box in the same pixels
    box = torch.rand(3, 4, generator=g) * 0.9 + 0.05  # student-normalized cx, cy, w, h
    in_teacher = torch.cat([(box[:, :2] * 64 + lo) / search_size, box[:, 2:] * 64 / search_size], 1)
    px_student = boxes_at_center(box, mine["size_map"], mine["offset_map"]) * 64
    px_teacher = boxes_at_center(in_teacher, theirs["size_map"], theirs["offset_map"]) * search_size
    px_teacher[:, :2] -= lo
    torch.testing.assert_close(px_student, px_teacher)


@pytest.mark.parametrize("over, message", [
    ({"search_size": 80}, "20 px per target side"),  # wider by a cell but at factor 4: a smaller target
    ({"search_size": 48, "search_factor": 3.0}, "a wider teacher crop must add whole cells"),  # narrower
    ({"search_size": 80, "search_factor": 5.0, "template_size": 48}, "template_size 48"),
])
def test_a_wider_teacher_that_does_not_align_is_refused(tmp_path, over, message):
    student = get_config("edge_patch").replace(**TINY_MODEL)
    path = _tiny_teacher(tmp_path / "t.pt", **over)
    with pytest.raises(ConfigError, match=message):
        load_teacher(tiny_config(tmp_path / "run", distill={"teacher": path}).distill, student)


@pytest.mark.parametrize("teachers", [1, 2])
def test_distillation_alone_pulls_the_student_towards_the_teacher(tmp_path, teachers):
    # every ground-truth term off: the loss is the teacher's terms alone, so both must fall
    paths = [_tiny_teacher(tmp_path / f"t{i}.pt", seed=123 + i) for i in range(teachers)]
    cfg = tiny_config(tmp_path, steps=30, ntc={"steps": 0}, ce_weight=0.0, siou_weight=0.0, l1_weight=0.0,
                      lr_drop_fraction=1.0,
                      distill={"teacher": paths[0] if teachers == 1 else paths, "score_weight": 1.0, "box_weight": 1.0})
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg  # what train_config.json holds reads back the same
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg  # through JSON: lists, not tuples
    train(cfg)
    log = [r for r in read_log(tmp_path) if r["stage"] == 1]
    for key, ratio in (("distill_kl", 0.5), ("distill_l1", 0.85)):
        first, last = sum(r[key] for r in log[:5]) / 5, sum(r[key] for r in log[-5:]) / 5
        assert last < ratio * first, (key, first, last)


DDP_SCRIPT = """
import json, os, sys, torch
from matrack_rt.train import TrainConfig
from matrack_rt.train.trainer import run_training
cfg = TrainConfig.from_dict(json.loads(open(sys.argv[1]).read()))
_, model = run_training(cfg)
torch.save(model.state_dict(), os.path.join(cfg.out_dir, f"rank{os.environ.get('RANK', '0')}.pt"))
"""


def test_torchrun_two_ranks_match_each_other_and_a_single_process(tmp_path):
    torchrun = str(Path(sys.executable).parent / "torchrun")
    assert Path(torchrun).exists(), "torchrun comes with torch; it must be beside the interpreter"
    script = tmp_path / "run.py"
    script.write_text(DDP_SCRIPT)
    # a small lr keeps the two runs on the same trajectory (Adam's first steps amplify the tiny
    # differences below into sign flips); wrong sample sharding would still show as a loss gap
    common = {"steps": 4, "ntc": {"steps": 0}, "checkpoint_every": 100, "bf16": False, "lr": 1e-5}
    ddp_dir, single_dir = tmp_path / "ddp", tmp_path / "single"
    (tmp_path / "ddp.json").write_text(json.dumps({**tiny_config(ddp_dir, batch_size=4, **common).to_dict()}))
    (tmp_path / "single.json").write_text(json.dumps({**tiny_config(single_dir, batch_size=8, **common).to_dict()}))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([torchrun, "--nproc_per_node", "2", "--master_port", "29533", str(script), str(tmp_path / "ddp.json")],
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    r = subprocess.run([sys.executable, str(script), str(tmp_path / "single.json")], capture_output=True, text=True,
                       env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    w0 = torch.load(ddp_dir / "rank0.pt", weights_only=True)
    w1 = torch.load(ddp_dir / "rank1.pt", weights_only=True)
    # Parameters are bit-identical; BatchNorm running statistics are per-rank buffers (DDP
    # broadcasts rank 0's at each forward, and rank 0 writes the checkpoints).
    params = [k for k in w0 if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert len(params) > 100
    for k in params:
        torch.testing.assert_close(w0[k], w1[k], rtol=0, atol=0, msg=f"ranks differ in {k}")
    ddp_loss = [r["loss"] for r in read_log(ddp_dir)]
    single_loss = [r["loss"] for r in read_log(single_dir)]
    assert len(ddp_loss) == len(single_loss) == 4
    # Same global samples. The head's BatchNorm normalizes with per-rank statistics (4 samples,
    # not 8; SyncBatchNorm needs a GPU) and that alone moves a step's loss by a few percent, so:
    # step 1 tightly, every step loosely, and the mean over steps in between.
    assert abs(ddp_loss[0] - single_loss[0]) <= 0.02 * single_loss[0], (ddp_loss, single_loss)
    for a, b in zip(ddp_loss, single_loss):
        assert abs(a - b) <= 0.1 * b, (ddp_loss, single_loss)
    assert abs(sum(ddp_loss) - sum(single_loss)) <= 0.03 * sum(single_loss), (ddp_loss, single_loss)


def test_compact_checkpoint_resumes_in_a_new_folder(tmp_path):
    from matrack_rt.train.trainer import compact_checkpoint

    cfg = tiny_config(tmp_path / "a", steps=20, ntc={"steps": 0})
    train(cfg, max_steps=10)
    small = compact_checkpoint(tmp_path / "a" / "last.pt", tmp_path / "small.pt")
    ck = read_checkpoint(small)
    assert "optimizer" not in ck and ck["step"] == 10
    assert all(v.dtype == torch.float16 for v in ck["state_dict"].values() if v.is_floating_point())
    assert small.stat().st_size < (tmp_path / "a" / "last.pt").stat().st_size
    cfg2 = tiny_config(tmp_path / "b", steps=12, ntc={"steps": 0}, resume_from=str(small), warmup_steps=4,
                       lr_drop_fraction=1.0)
    train(cfg2)
    log = read_log(tmp_path / "b")
    assert [r["step"] for r in log] == [11, 12]
    # no optimizer state in a compact checkpoint: the lr warms up again from the resume step
    assert [r["lr"] for r in log] == pytest.approx([1e-3 / 4, 2e-3 / 4])


def test_average_of_checkpoints_is_the_mean_of_their_weights_and_resumes(tmp_path):
    from matrack_rt.train.trainer import average_checkpoints

    for name, seed in (("a", 1), ("b", 2)):
        train(tiny_config(tmp_path / name, steps=20, ntc={"steps": 0}, seed=seed), max_steps=10)
    a, b = (read_checkpoint(tmp_path / n / "last.pt")["state_dict"] for n in "ab")
    out = average_checkpoints([tmp_path / "a" / "last.pt", tmp_path / "b" / "last.pt"], tmp_path / "avg.pt")
    ck = read_checkpoint(out)
    assert ck["stage"] == 1 and ck["step"] == 10 and "optimizer" not in ck
    moved = [k for k, v in a.items() if v.is_floating_point() and not torch.equal(v, b[k])]
    assert len(moved) > 10  # two seeds: different weights, so the mean is neither
    for k in moved:
        torch.testing.assert_close(ck["state_dict"][k].float(), (a[k] + b[k]) / 2, atol=2e-3, rtol=1e-3)
    load_checkpoint(out)  # a model loads it strictly
    cfg = tiny_config(tmp_path / "c", steps=12, ntc={"steps": 0}, resume_from=str(out))
    train(cfg)
    assert [r["step"] for r in read_log(tmp_path / "c")] == [11, 12]


@pytest.mark.parametrize("other, message", [
    ({"embed_dim": 48}, "configuration differs .* in \\['embed_dim'\\]"),
    (None, "at least two checkpoints"),
])
def test_average_refuses_checkpoints_of_different_models(tmp_path, other, message):
    from matrack_rt.train.trainer import average_checkpoints

    train(tiny_config(tmp_path / "a", steps=2, ntc={"steps": 0}))
    sources = [tmp_path / "a" / "final.pt"]
    if other is not None:
        train(tiny_config(tmp_path / "b", steps=2, ntc={"steps": 0}, model_overrides={**TINY_MODEL, **other}))
        sources.append(tmp_path / "b" / "final.pt")
    with pytest.raises(ConfigError, match=message):
        average_checkpoints(sources, tmp_path / "avg.pt")
    assert not (tmp_path / "avg.pt").exists()


@pytest.mark.parametrize("step, warm_from, expected", [
    (0, 0, 0.25), (3, 0, 1.0), (10, 0, 1.0),          # fresh run: warm-up over the first 4 steps
    (10, 10, 0.25), (12, 10, 0.75), (14, 10, 1.0),    # resumed without optimizer state at step 10
    (80, 0, 0.1), (80, 79, 0.1 * 0.5),                # after the drop at 0.8 x 100, warm-up on top
])
def test_lr_schedule(step, warm_from, expected):
    from matrack_rt.train.trainer import _lr_at

    assert _lr_at(1.0, step, 100, 4, 0.8, 0.1, warm_from) == pytest.approx(expected)


@pytest.mark.parametrize("step, expected", [
    (0, 1.0), (6, 1.0), (7, 0.1), (9, 0.1),     # cycle 10, the last 3 updates low: those ending at 8, 9, 10
    (10, 1.0), (16, 1.0), (17, 0.1), (19, 0.1),  # the next cycle, the same
    (80, 0.1), (84, 0.1),                        # after the drop at 0.8 x 100 every update is low
])
def test_cyclic_lr_schedule_ends_every_cycle_low(step, expected):
    from matrack_rt.train.trainer import _lr_at

    assert _lr_at(1.0, step, 100, 0, 0.8, 0.1, 0, 10, 3) == pytest.approx(expected)


@pytest.mark.parametrize("requested, device, flags, expected", [
    (True, "cpu", frozenset({"avx2", "amx_bf16"}), True),       # AMX: native bf16, kept
    (True, "cpu", frozenset({"avx512f", "avx512_bf16"}), True),
    (True, "cpu", frozenset({"avx2", "fma"}), False),           # AVX2 only: emulated, fp32 instead
    (True, "cpu", frozenset({"avx512f", "avx512bw"}), False),   # AVX-512 without its bf16 extension
    (True, "cpu", None, True),                                  # flags unknown: as asked
    (True, "cuda", frozenset({"avx2"}), True),                  # a GPU does not read the CPU's flags
    (False, "cpu", frozenset({"amx_bf16"}), False),             # never turned on where it was not asked
])
def test_bf16_autocast_only_where_the_cpu_runs_it_natively(requested, device, flags, expected):
    assert use_bf16(requested, device, flags) is expected


@pytest.mark.parametrize("text, expected", [
    ("processor\t: 0\nflags\t\t: fpu avx2 amx_bf16\n\nprocessor\t: 1\nflags\t\t: fpu\n", {"fpu", "avx2", "amx_bf16"}),
    ("processor\t: 0\nFeatures\t: fp asimd bf16\n", None),   # an ARM cpuinfo names them otherwise
])
def test_cpu_flags_reads_the_first_cpu(tmp_path, text, expected):
    path = tmp_path / "cpuinfo"
    path.write_text(text)
    assert cpu_flags(path) == (frozenset(expected) if expected is not None else None)
    assert cpu_flags(tmp_path / "missing") is None


def test_stem_weights_need_a_pretrained_stem(tmp_path):
    with pytest.raises(ConfigError, match="patch stem"):
        tiny_config(tmp_path, stem_weights="weights/mobilenet_v2-b0353104.pth")


def test_training_refuses_a_stem_weights_file_that_does_not_match(tmp_path):
    from matrack_rt.errors import WeightsError

    bad = tmp_path / "mobilenet_v2-b0353104.pth"
    torch.save({"features.0.0.weight": torch.zeros(32, 3, 3, 3)}, bad)
    cfg = tiny_config(tmp_path / "run", model="edge", stem_weights=str(bad))
    with pytest.raises(WeightsError, match="sha256"):
        train(cfg)
    assert not (tmp_path / "run" / "last.pt").exists()  # nothing trained on a wrong stem


def test_time_budget_stops_with_a_checkpoint_and_the_next_run_resumes(tmp_path):
    cfg = tiny_config(tmp_path, model="edge", steps=10_000, ntc={"steps": 0}, time_budget_minutes=0.05)
    path = train(cfg)  # 3 s of budget: stops long before 10,000 steps
    ck = read_checkpoint(path)
    assert path.name == "last.pt" and ck["stage"] == 1 and 0 < ck["step"] < 10_000
    first = ck["step"]
    train(cfg)
    assert read_checkpoint(tmp_path / "last.pt")["step"] > first
    steps = [r["step"] for r in read_log(tmp_path) if r["stage"] == 1]
    assert steps == sorted(steps) and steps[-1] > first


TINY_TOML = """
name = "smoke"
model = "edge_patch"
model_overrides = {{ search_size = 64, template_size = 32, embed_dim = 32, depth = 2, num_heads = 2, mhb_heads = 2, aktg_hidden = 8, head_channels = [16, 8, 8, 8], ntc_dim = 16 }}
out_dir = "{out}"
steps = 10000
batch_size = 8
num_workers = 1
log_every = 1
checkpoint_every = 1000
threads = 1
[[sources]]
kind = "synthetic"
weight = 1.0
options = {{ width = 160, height = 120 }}
[ntc]
steps = 0
"""


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_stop_signal_ends_the_run_with_a_checkpoint_at_the_step_reached(tmp_path, signum):
    # a DataLoader worker (num_workers = 1) gets the signal too, as from a terminal's Ctrl-C or pkill -f
    out = tmp_path / "run"
    (tmp_path / "tiny.toml").write_text(TINY_TOML.format(out=out.as_posix()))
    proc = subprocess.Popen([sys.executable, "-m", "matrack_rt.train", str(tmp_path / "tiny.toml")],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while not ((out / "log.jsonl").is_file() and len(read_log(out)) >= 3):
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[0]
            time.sleep(0.2)
        os.killpg(proc.pid, signum)  # the whole group: the main process and its worker
        output = proc.communicate(timeout=120)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, output
    assert "stopping after this step with a checkpoint" in output
    ck = read_checkpoint(out / "last.pt")  # checkpoint_every = 1000: only the stop wrote it
    logged = [r["step"] for r in read_log(out) if r["stage"] == 1]
    assert ck["stage"] == 1 and ck["step"] == logged[-1] and 3 <= ck["step"] < 10_000
    assert not (out / "final.pt").exists()


@pytest.mark.parametrize("path", sorted((Path(__file__).resolve().parents[2] / "configs").glob("*.toml")),
                         ids=lambda p: p.name)
def test_shipped_training_configs_parse(path):
    cfg = TrainConfig.load(path)
    assert cfg.steps > 0 and cfg.sources

    stem = get_config(cfg.model).stem
    assert bool(cfg.stem_weights) == (stem != "patch")  # a pretrained stem always names its weights
    if cfg.distill is not None:  # committed teachers that take the trained model's crops
        teachers = [str(path.parents[1] / t) for t in cfg.distill.teachers]
        assert all(Path(t).is_file() for t in teachers), teachers
        mcfg = get_config(cfg.model).replace(**cfg.model_overrides)
        load_teacher(dataclasses.replace(cfg.distill, teacher=teachers[0] if len(teachers) == 1 else teachers), mcfg)


def test_the_shipped_recipe_resumes_from_its_committed_start_and_reproduces_the_shipped_architecture():
    root = Path(__file__).resolve().parents[2]
    cfg = TrainConfig.load(root / "configs" / "matrack_edge.toml")
    assert cfg.resume_from == "checkpoints/matrack_edge_start.pt" and cfg.time_budget_minutes > 0
    assert cfg.distill is not None and cfg.distill.teachers == ("checkpoints/matrack_edge_teacher.pt",)
    built = get_config(cfg.model).replace(**cfg.model_overrides).to_dict()
    for name in ("matrack_edge_start.pt", "matrack_edge.pt"):  # where the stage starts, and what it gave
        want = torch.load(root / "checkpoints" / name, map_location="cpu", weights_only=True)["config"]
        assert {k: v for k, v in built.items() if k != "name"} == {k: v for k, v in want.items() if k != "name"}, name


def test_compact_of_a_finished_run_resumes_with_more_stage1_steps(tmp_path):
    from matrack_rt.train.trainer import compact_checkpoint

    final = train(tiny_config(tmp_path / "a", steps=6, ntc={"steps": 2}))
    small = read_checkpoint(compact_checkpoint(final, tmp_path / "small.pt"))
    assert (small["stage"], small["step"]) == (1, 6)
    train(tiny_config(tmp_path / "b", steps=9, ntc={"steps": 2}, resume_from=str(tmp_path / "small.pt")))
    log = read_log(tmp_path / "b")
    assert [r["step"] for r in log if r["stage"] == 1] == [7, 8, 9]
    assert [r["step"] for r in log if r["stage"] == 2] == [1, 2]


@pytest.mark.parametrize("min_side, region", [(0, 20.0), (64, 64.0), (16, 20.0)])
def test_training_search_crops_use_the_runtime_region_floor(min_side, region):
    import numpy as np

    from matrack_rt.config import get_config
    from matrack_rt.train.data import JitterConfig, make_sample

    cfg = get_config("edge").replace(search_min_side=min_side)
    still = JitterConfig(search_scale=0, search_center=0, flip_probability=0, blur_probability=0, color_jitter=0)
    frame = np.zeros((200, 200, 3), np.uint8)
    box = np.array([100.0, 60.0, 5.0, 5.0])
    view = (frame, box, True)
    s = make_sample([view, view, view], cfg, still, np.random.default_rng(0))
    # a 5 px target in a `region` px region: 5 / region of the crop, centred; the templates keep their rule
    np.testing.assert_allclose(s["box"].numpy(), [0.5, 0.5, 5 / region, 5 / region], atol=1e-6)
    assert s["template_static"].shape == (cfg.template_size, cfg.template_size, 3)


@pytest.mark.parametrize("probability, max_scale, sizes", [
    (0.0, 3.0, (0.25, 0.25)),    # off: every crop is the tracker's ordinary region (20 px for a 5 px target)
    (1.0, 1.0, (0.25, 0.25)),    # widened by at most 1x: the same region
    (1.0, 2.0, (0.125, 0.25)),   # widened by U(1, 2): the target is 1/2 to 1 times its ordinary size
    (1.0, 3.0, (0.25 / 3, 0.25)),
])
def test_wide_search_crops_shrink_the_target_as_the_lost_search_does(probability, max_scale, sizes):
    import numpy as np

    from matrack_rt.config import get_config
    from matrack_rt.train.data import JitterConfig, make_sample

    cfg = get_config("edge").replace(search_min_side=16)
    jit = JitterConfig(search_scale=0, search_center=0, flip_probability=0, blur_probability=0, color_jitter=0,
                       wide_probability=probability, wide_max_scale=max_scale)
    frame = np.zeros((200, 200, 3), np.uint8)
    view = (frame, np.array([100.0, 60.0, 5.0, 5.0]), True)
    widths = np.array([make_sample([view] * 3, cfg, jit, np.random.default_rng(seed))["box"][2].item()
                       for seed in range(12)])
    assert widths.min() >= sizes[0] - 1e-6 and widths.max() <= sizes[1] + 1e-6
    if sizes[0] < sizes[1]:  # drawn across the range, not pinned to one end
        assert widths.max() - widths.min() > (sizes[1] - sizes[0]) / 3


@pytest.mark.parametrize("field, value", [
    ("wide_probability", 1.5), ("wide_probability", -0.1), ("wide_max_scale", 0.5), ("negative_probability", 2),
    ("search_center", -1.0), ("color_jitter", float("nan")), ("flip_probability", True),
    ("dynamic_template_scale", -0.1), ("dynamic_template_center", float("inf")), ("dynamic_template_scale", True),
])
def test_jitter_config_rejects_out_of_range_values(field, value):
    from matrack_rt.train.data import JitterConfig

    with pytest.raises(ConfigError, match=f"jitter.{field}"):
        JitterConfig(**{field: value})


@pytest.mark.parametrize("dynamic_scale, dynamic_center, dynamic_moves", [
    (None, None, False),   # unset: the dynamic template is cropped as the static one (unjittered here)
    (0.0, 0.0, False),
    (0.3, 0.0, True),      # scale only: the target's drawn size changes from sample to sample
    (0.0, 0.5, True),      # centre only
    (0.13, 0.25, True),    # the shipped recipe's setting
])
def test_dynamic_template_jitter_moves_only_the_dynamic_crop(dynamic_scale, dynamic_center, dynamic_moves):
    import numpy as np

    from matrack_rt.config import get_config
    from matrack_rt.train.data import JitterConfig, make_sample

    cfg = get_config("edge")
    base = dict(search_scale=0.25, search_center=3.0, flip_probability=0, blur_probability=0, color_jitter=0)
    plain = JitterConfig(**base)
    jit = JitterConfig(**base, dynamic_template_scale=dynamic_scale, dynamic_template_center=dynamic_center)
    rng = np.random.default_rng(7)
    frame = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    view = (frame, np.array([140.0, 100.0, 30.0, 24.0]), True)
    for seed in range(4):
        a = make_sample([view] * 3, cfg, plain, np.random.default_rng(seed))
        b = make_sample([view] * 3, cfg, jit, np.random.default_rng(seed))
        # the static template and the search crop (and so the sample stream) stay as they were
        np.testing.assert_array_equal(np.asarray(a["template_static"]), np.asarray(b["template_static"]))
        np.testing.assert_array_equal(np.asarray(a["search"]), np.asarray(b["search"]))
        np.testing.assert_array_equal(a["box"].numpy(), b["box"].numpy())
        moved = not np.array_equal(np.asarray(a["template_dynamic"]), np.asarray(b["template_dynamic"]))
        assert moved == dynamic_moves, seed


@pytest.mark.parametrize("min_side, region", [(0, 10), (24, 24), (8, 10)])
def test_training_template_crops_use_the_runtime_template_floor(min_side, region):
    import numpy as np

    from matrack_rt.config import get_config
    from matrack_rt.train.data import JitterConfig, make_sample

    cfg = get_config("edge").replace(search_min_side=48, template_min_side=min_side)
    still = JitterConfig(search_scale=0, search_center=0, flip_probability=0, blur_probability=0, color_jitter=0)
    frame = np.zeros((200, 200, 3), np.uint8)
    frame[60:65, 100:105] = 255
    box = np.array([100.0, 60.0, 5.0, 5.0])
    view = (frame, box, True)
    s = make_sample([view, view, view], cfg, still, np.random.default_rng(0))
    for key in ("template_static", "template_dynamic"):  # the same rule as Tracker's template crop
        columns = np.flatnonzero(np.asarray(s[key]).max(axis=(0, 2)) > 127)
        assert abs(len(columns) - 5 * cfg.template_size / region) <= 1, key


@pytest.mark.parametrize("depth, error", [(1, None), (2, None), (0, "depth must be"), (3, "depth must be")])
def test_compact_with_fewer_blocks_keeps_a_prefix_and_fine_tunes(tmp_path, depth, error):
    from matrack_rt.model import MATrack
    from matrack_rt.config import MATrackConfig
    from matrack_rt.train.trainer import compact_checkpoint

    train(tiny_config(tmp_path / "a", steps=4, ntc={"steps": 0}))  # depth 2
    full = read_checkpoint(tmp_path / "a" / "final.pt")
    if error:
        with pytest.raises(ConfigError, match=error):
            compact_checkpoint(tmp_path / "a" / "final.pt", tmp_path / "small.pt", depth=depth)
        assert not (tmp_path / "small.pt").exists()
        return
    small = read_checkpoint(compact_checkpoint(tmp_path / "a" / "final.pt", tmp_path / "small.pt", depth=depth))
    assert small["config"]["depth"] == depth
    model = MATrack(MATrackConfig.from_dict(small["config"]))
    model.load_state_dict(small["state_dict"])  # strict: exactly the keys of a depth-N model
    blocks = {k.split(".")[1] for k in small["state_dict"] if k.startswith("blocks.")}
    assert blocks == {str(i) for i in range(depth)}
    for k, v in small["state_dict"].items():  # everything kept is the same tensor (fp16)
        torch.testing.assert_close(v, full["state_dict"][k].to(v.dtype), rtol=0, atol=0)
    over = {**TINY_MODEL, "depth": depth}
    train(tiny_config(tmp_path / "b", steps=6, ntc={"steps": 0}, model_overrides=over,
                      resume_from=str(tmp_path / "small.pt")))
    assert [r["step"] for r in read_log(tmp_path / "b")] == [5, 6]


@pytest.mark.parametrize("checkpoint", ["checkpoints/matrack_edge.pt", "checkpoints/matrack_edge_teacher.pt"])
def test_the_gpu_training_script_writes_a_valid_config(checkpoint):
    """training/gpu_train.sh has not run on a GPU here: its TOML must at least parse and validate, and the
    model it builds must be the checkpoint's architecture and crop rule (the shipped one and its teacher)."""
    import re
    import subprocess
    import sys
    import tomllib

    from matrack_rt.config import get_config

    root = Path(__file__).resolve().parents[2]
    script = (root / "training" / "gpu_train.sh").read_text()
    assert 'ckpt="${CKPT:-checkpoints/matrack_edge.pt}"' in script  # the shipped model's compact
    ckpt = str(root / checkpoint)
    snippet = re.search(r'overrides=\$\(python -c "\n(.*?)"\)\n', script, re.S).group(1).replace("$ckpt", ckpt)
    overrides = subprocess.run([sys.executable, "-c", snippet], capture_output=True, text=True, check=True).stdout.strip()
    body = re.search(r'cat > "\$out/gpu.toml" <<TOML\n(.*?)\nTOML\n', script, re.S).group(1)
    values = {"overrides": overrides, "out": "/tmp/x", "ckpt": ckpt,
              "((step + 3000))": "43000", "minutes": "8", "data": "/tmp/gpu_data"}
    for key, value in values.items():
        body = body.replace("$" + key, value)
    assert "$" not in body, body
    cfg = TrainConfig.from_dict(tomllib.loads(body))
    assert cfg.device == "cuda" and cfg.presence_weight > 0 and cfg.jitter.wide_probability > 0
    want = torch.load(ckpt, map_location="cpu", weights_only=True)["config"]
    got = get_config(cfg.model).replace(**cfg.model_overrides).to_dict()
    assert {k: v for k, v in got.items() if k != "name"} == {k: v for k, v in want.items() if k != "name"}
