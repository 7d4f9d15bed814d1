"""Training: stage 1 (backbone, MHB, AKTG, head) on 2*CE + 2*SIoU, stage 2 (NTC only, BCE).

One TOML file per run (``TrainConfig``); checkpoints hold the config dict and state_dicts and are
written atomically, so ``matrack-rt train --config FILE`` resumes where a killed run stopped.
Runs under ``torchrun`` as DDP (gloo on CPU, nccl on GPU); each rank takes its slice of the global
sample stream (``ShardedSampler``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from ..config import MATrackConfig, get_config
from ..errors import ConfigError
from ..model import MATrack, load_checkpoint, load_pretrained_vit, read_checkpoint, save_checkpoint
from ..model.layers import sample_pos_table
from ..model.matrack import ConfidenceView, PredictView
from ..session import cpuinfo_field
from .data import JitterConfig, PairDataset, ShardedSampler
from .prune import prune_head, prune_mlp, pruned_config
from .losses import (
    box_iou_cxcywh, boxes_at_center, decode_argmax, gaussian_target, presence_loss, score_ce, score_distill_kl,
    siou_loss,
)
from .sources import build_source


@dataclass(frozen=True)
class SourceConfig:
    kind: str
    weight: float = 1.0
    root: str | None = None
    options: dict = field(default_factory=dict)


@dataclass(frozen=True)
class NTCStageConfig:
    steps: int = 0
    lr: float = 1e-4
    batch_size: int = 32
    negative_probability: float = 0.5
    iou_threshold: float = 0.5  # label 1 when the predicted box has IoU >= this with the truth


def _check_weight(name: str, v: Any) -> None:
    """A loss weight (or temperature) as a config file may give it: a finite number >= 0, not a bool."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
        raise ConfigError(f"{name} must be a finite number >= 0, got {v!r}")


@dataclass(frozen=True)
class DistillConfig:
    """A frozen teacher's predictions as further stage-1 targets (ours; README deviation 27).

    ``teacher`` is a matrack-rt checkpoint whose model takes the same crops as the trained one (template and
    search size and factor), or a list of such checkpoints (ours): an
    ensemble whose score logits, size and offset maps are averaged, e.g. runs of one recipe with other seeds,
    so the student is pulled towards what they agree on rather than one run's own failures. ``score_weight``
    weighs the KL of the score-map softmaxes at ``temperature``
    (every sample, the target-absent crops too: where the teacher puts its mass there is what it knows about
    distractors), ``box_weight`` the L1 between the two models' boxes read at the true centre cell (visible
    samples). The ground-truth terms stay as they are."""

    teacher: str | tuple[str, ...]
    score_weight: float = 1.0
    box_weight: float = 0.0
    temperature: float = 1.0

    def __post_init__(self) -> None:
        paths = self.teacher if isinstance(self.teacher, (list, tuple)) else [self.teacher]
        if not paths or any(not isinstance(p, str) or not p for p in paths) or len(set(paths)) != len(paths):
            raise ConfigError(f"[distill] teacher must be a checkpoint path or a list of distinct ones, "
                              f"got {self.teacher!r}")
        if isinstance(self.teacher, list):  # as a config file gives it; a tuple keeps the frozen config hashable
            object.__setattr__(self, "teacher", tuple(self.teacher))
        for key in ("score_weight", "box_weight", "temperature"):
            _check_weight(f"[distill] {key}", getattr(self, key))
        if not self.temperature > 0:
            raise ConfigError(f"[distill] temperature must be > 0, got {self.temperature!r}")

    @property
    def teachers(self) -> tuple[str, ...]:
        return self.teacher if isinstance(self.teacher, tuple) else (self.teacher,)


# the configuration fields that fix what a crop holds: a teacher must agree on every one
CROP_FIELDS = ("template_size", "search_size", "template_factor", "search_factor")
TEACHER_OUTPUTS = ("score_logits", "size_map", "offset_map")  # what distill_loss reads


class TeacherEnsemble(nn.Module):
    """Several frozen teachers as one: the mean of their score logits (a product of their score-map softmaxes,
    renormalized), size maps and offset maps."""

    def __init__(self, teachers: list[MATrack]) -> None:
        super().__init__()
        self.members = nn.ModuleList(teachers)

    def predict(self, template_static, template_dynamic, search) -> dict[str, torch.Tensor]:
        outs = [m.predict(template_static, template_dynamic, search) for m in self.members]
        return {k: torch.stack([o[k] for o in outs]).mean(0) for k in TEACHER_OUTPUTS}


class PaddedTeacher(nn.Module):
    """A teacher whose search crop is wider than the student's by whole score cells at the same pixels per target
    side (ours: e.g. a 128 px model at 4 target sides teaching a 112 px one at 3.5).

    Centred crops of the two sizes put their cells half a cell apart (8 x 8 against 7 x 7 at stride 16). The
    teacher is given the student's own crop, zero-padded (the value a crop past the frame's edge has) by
    whole cells, half of them (rounded down) before (top, left) and the rest after (bottom, right), so the
    student's cells are exactly the teacher's cells ``cells``; its maps are read there. Score logits and offsets (in
    cells) carry over; sizes are fractions of the crop side, so they are scaled by teacher side / student side."""

    def __init__(self, teacher: MATrack, student: MATrackConfig) -> None:
        super().__init__()
        self.teacher = teacher
        stride = student.output_stride
        extra = (teacher.config.search_size - student.search_size) // stride
        before = extra // 2
        self.pad_px = (before * stride, (extra - before) * stride)
        self.cells = slice(before, before + student.feat_size)
        self.size_scale = teacher.config.search_size / student.search_size

    def predict(self, template_static, template_dynamic, search) -> dict[str, torch.Tensor]:
        lo, hi = self.pad_px
        # NHWC: the last dimension's pad comes first (channels none, then width, then height)
        padded = nn.functional.pad(search, (0, 0, lo, hi, lo, hi))
        out = self.teacher.predict(template_static, template_dynamic, padded)
        read = {k: out[k][..., self.cells, self.cells] for k in TEACHER_OUTPUTS}
        read["size_map"] = read["size_map"] * self.size_scale
        return read


def padded_alignment(teacher: MATrackConfig, student: MATrackConfig) -> str | None:
    """Why a teacher with another search crop cannot be read on the student's cells (None: it can; PaddedTeacher)."""
    # crop sides are multiples of the 16 px output stride (MATrackConfig), so a wider crop adds whole cells
    if teacher.search_size <= student.search_size:
        return (f"search_size {teacher.search_size} (student {student.search_size}; a wider teacher crop must add "
                f"whole cells of {student.output_stride} px)")
    if not math.isclose(teacher.search_size / teacher.search_factor, student.search_size / student.search_factor):
        return (f"{teacher.search_size / teacher.search_factor:g} px per target side (search_size / search_factor; "
                f"student {student.search_size / student.search_factor:g})")
    return None


def load_teacher(dcfg: DistillConfig, student: MATrackConfig) -> MATrack | PaddedTeacher | TeacherEnsemble:
    """The frozen teacher (or ensemble of teachers) in eval mode (no dropout, no Gumbel noise in its gates), a
    wider one wrapped in :class:`PaddedTeacher`, refused with the fields that differ when a teacher's crops are
    neither the student's nor alignable with them."""
    teachers = []
    for path in dcfg.teachers:
        teacher = load_checkpoint(path)  # eval mode; fp16 compact weights load into fp32 parameters
        tcfg = teacher.config
        differ = [k for k in CROP_FIELDS if getattr(tcfg, k) != getattr(student, k)]
        templates_differ = any(k.startswith("template") for k in differ)
        why = padded_alignment(tcfg, student) if differ and not templates_differ else None
        if templates_differ or why:
            listed = ", ".join(f"{k} {getattr(tcfg, k)} (student {getattr(student, k)})" for k in differ)
            raise ConfigError(f"[distill] teacher {path} takes other crops than the trained model: {listed}; "
                              f"expected the same {', '.join(CROP_FIELDS)}, or the same templates and a search crop "
                              f"wider by whole cells at the same px per target side"
                              + (f" (it differs in {why})" if why else ""))
        teacher = teacher.requires_grad_(False)
        teachers.append(PaddedTeacher(teacher, student).eval() if differ else teacher)
    return teachers[0] if len(teachers) == 1 else TeacherEnsemble(teachers).eval()


def distill_loss(out: dict, teacher_out: dict, batch: dict, dcfg: DistillConfig) -> tuple[torch.Tensor, dict]:
    """The [distill] terms (DistillConfig) of one batch and their values for the log."""
    kl = score_distill_kl(out["score_logits"].float(), teacher_out["score_logits"].float(), dcfg.temperature).mean()
    loss, parts = dcfg.score_weight * kl, {"distill_kl": kl.item()}
    if dcfg.box_weight:
        vis, box = batch["visible"], batch["box"]
        mine = boxes_at_center(box, out["size_map"].float(), out["offset_map"].float())
        theirs = boxes_at_center(box, teacher_out["size_map"].float(), teacher_out["offset_map"].float())
        l1 = ((mine - theirs).abs().sum(1) * vis).sum() / vis.sum().clamp(min=1)
        loss = loss + dcfg.box_weight * l1
        parts["distill_l1"] = l1.item()
    return loss, parts


@dataclass(frozen=True)
class TrainConfig:
    """One training run. Loss weights default to the paper's (2, 2, no L1); ``l1_weight`` adds
    OSTrack's L1 box term, an addition of ours for short from-scratch runs."""

    name: str
    model: str = "edge"
    model_overrides: dict = field(default_factory=dict)
    out_dir: str = "runs/default"
    steps: int = 1000
    batch_size: int = 32
    lr: float = 1e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 0
    lr_drop_fraction: float = 0.8  # paper: x0.1 after epoch 120 of 150
    lr_drop_factor: float = 0.1
    grad_clip: float = 0.1
    bf16: bool = True
    threads: int = 0  # 0: torch's default
    num_workers: int = 1
    seed: int = 0
    checkpoint_every: int = 100
    # Every N stage-1 steps (0: never) a compact copy of the weights, snap_<step>.pt, is kept beside last.pt, so
    # the tail of a run can be averaged (``--average``; SWA) without a watcher on last.pt.
    snapshot_every: int = 0
    # Tail averaging in the run itself (SWA; 0: off): stage 1's result, which the NTC stage trains on and final.pt
    # holds, is the uniform average of this run's snapshots at steps >= N and of its end point (kept as
    # snap_<steps>.pt too), what `--average` of those files gives by hand.
    tail_average_from: int = 0
    # Cyclic rate for the tail average (0: off): in every cycle of lr_cycle_steps (absolute step multiples, as
    # the snapshots) the last lr_cycle_low_steps run at lr * lr_drop_factor, so with snapshot_every equal to the
    # cycle each averaged point ends in a low-rate tail (Izmailov et al.'s cyclical SWA).
    lr_cycle_steps: int = 0
    lr_cycle_low_steps: int = 0
    log_every: int = 10
    ce_weight: float = 2.0
    siou_weight: float = 2.0
    l1_weight: float = 0.0
    # Presence term (ours): BCE on the score logit that the runtime thresholds, 1 at the true centre cell of
    # a visible target, 0 at the highest cell of a crop without it. The paper's softmax CE over positions is
    # blind to a constant added to every logit, so without this term nothing trains the sigmoid score's
    # level that the lost-target threshold reads (measured: on synthetic sequences whose target leaves the
    # view, the tracker stayed "ok" on background and look-alikes while the target was out).
    presence_weight: float = 0.0
    init_from: str = ""  # a timm/MAE/OSTrack/OTETrack ViT checkpoint
    resume_from: str = ""  # a (compact) checkpoint to continue from when out_dir holds no last.pt
    # ImageNet weights for a pretrained stem (config.stem != "patch"), sha256-checked; loaded only
    # when the run starts fresh (a resumed run has them in its checkpoint already).
    stem_weights: str = ""
    stem_lr_scale: float = 0.1  # the pretrained stem learns at lr * this (OSTrack: backbone x0.1)
    # Wall-clock budget of this invocation in minutes (0: none): when it is spent the run writes
    # last.pt and stops cleanly; the next invocation resumes from there.
    time_budget_minutes: float = 0.0
    device: str = "auto"  # "auto" (CUDA when available), "cpu" or "cuda"
    sources: tuple[SourceConfig, ...] = (SourceConfig("synthetic", 3.0), SourceConfig("still", 1.0))
    jitter: JitterConfig = JitterConfig()
    ntc: NTCStageConfig = NTCStageConfig()
    distill: DistillConfig | None = None

    def __post_init__(self) -> None:
        if self.steps < 0 or self.batch_size < 1 or not self.lr > 0:
            raise ConfigError(f"steps >= 0, batch_size >= 1 and lr > 0 required, got {self.steps}, {self.batch_size}, {self.lr}")
        if not self.sources:
            raise ConfigError("at least one [[sources]] entry is required")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ConfigError(f"device must be auto, cpu or cuda, got {self.device!r}")
        for key in ("ce_weight", "siou_weight", "l1_weight", "presence_weight"):
            _check_weight(key, getattr(self, key))
        if self.checkpoint_every < 1 or self.snapshot_every < 0:
            raise ConfigError(f"checkpoint_every >= 1 and snapshot_every >= 0 required, got "
                              f"{self.checkpoint_every}, {self.snapshot_every}")
        if self.tail_average_from:
            every = self.snapshot_every
            if every < 1 or self.tail_average_from < 1 or not tail_snapshot_steps(self.tail_average_from, every,
                                                                                    self.steps - 1):
                raise ConfigError(
                    f"tail_average_from = {self.tail_average_from} needs snapshot_every >= 1 and a snapshot step at or "
                    f"after it and before steps (two points to average), got snapshot_every = {every}, "
                    f"steps = {self.steps}")
        if self.lr_cycle_steps or self.lr_cycle_low_steps:
            if not 0 < self.lr_cycle_low_steps < self.lr_cycle_steps:
                raise ConfigError(f"0 < lr_cycle_low_steps < lr_cycle_steps required, got {self.lr_cycle_low_steps}, "
                                  f"{self.lr_cycle_steps}")
        if not self.stem_lr_scale > 0 or self.time_budget_minutes < 0:
            raise ConfigError(f"stem_lr_scale > 0 and time_budget_minutes >= 0 required, got "
                              f"{self.stem_lr_scale}, {self.time_budget_minutes}")
        mcfg = get_config(self.model).replace(**self.model_overrides)
        if self.stem_weights and mcfg.stem == "patch":
            raise ConfigError(f"stem_weights is set but model {self.model!r} has the patch stem (no pretrained CNN)")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        d = dict(d)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown training config keys {unknown}; allowed: {sorted(known)}")
        try:
            if "sources" in d:
                d["sources"] = tuple(SourceConfig(**s) for s in d["sources"])
            if "jitter" in d:
                d["jitter"] = JitterConfig(**d["jitter"])
            if "ntc" in d:
                d["ntc"] = NTCStageConfig(**d["ntc"])
            if d.get("distill") is not None:
                d["distill"] = DistillConfig(**d["distill"])
            return cls(**d)
        except TypeError as exc:
            raise ConfigError(f"bad training config: {exc}") from exc

    @classmethod
    def load(cls, path: str | Path) -> TrainConfig:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"training config not found: {path}")
        with open(path, "rb") as fh:
            return cls.from_dict(tomllib.load(fh))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# --- distributed helpers -------------------------------------------------------------------------
def _dist_setup() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return (dist.get_rank(), world) if world > 1 else (0, 1)


def _global_mean(value: torch.Tensor, world: int) -> float:
    """The loss averaged over ranks (what a single process with the global batch would log)."""
    if world > 1:
        value = value.clone()
        dist.all_reduce(value)
        value /= world
    return value.item()


def compact_checkpoint(src: str | Path, dst: str | Path, depth: int | None = None, mlp_hidden: int | None = None,
                       head_channels: tuple[int, int, int, int] | None = None, search_size: int | None = None,
                       search_factor: float | None = None) -> Path:
    """A small resumable copy of a training checkpoint: fp16 weights, stage and step, no optimizer
    state (AdamW's moments re-estimate within a few dozen steps). About a quarter of ``last.pt``.

    With ``depth`` (at most the checkpoint's), only the first ``depth`` O-ViT blocks are kept and the
    configuration says so: a start for fine-tuning a shallower, faster model (resume it with
    ``model_overrides = { depth = N }``). A prefix, because the blocks alternate their token grouping
    (even / odd): every kept block keeps the grouping it was trained with.

    ``mlp_hidden`` / ``head_channels`` narrow every block's MLP and the head's branches, keeping the
    units with the largest weights (``prune``): a start for fine-tuning a faster model. The result
    is checked by loading it strictly into the model its configuration describes; nothing is
    written when that fails.

    ``search_size`` / ``search_factor`` change the search crop (a smaller crop is a faster graph 1):
    the search positional tables are read where the new tokens fall (``search_positions``), every
    other weight is kept."""
    ckpt = read_checkpoint(src)
    config = dict(ckpt["config"])
    keep = ckpt["state_dict"]
    if search_size is not None or search_factor is not None:
        config, keep = search_positions(config, keep, search_size, search_factor)
    if depth is not None:
        if isinstance(depth, bool) or not isinstance(depth, int) or not 1 <= depth <= config["depth"]:
            raise ConfigError(f"depth must be an int in [1, {config['depth']}] (the checkpoint's {src}), got {depth!r}")
        dropped = tuple(f"blocks.{i}." for i in range(depth, config["depth"]))
        keep = {k: v for k, v in keep.items() if not k.startswith(dropped)}
        config["depth"] = depth
    if mlp_hidden is not None or head_channels is not None:
        config = pruned_config(config, mlp_hidden, head_channels)
        if mlp_hidden is not None:
            keep = prune_mlp(keep, config["depth"], mlp_hidden)
        if head_channels is not None:
            keep = prune_head(keep, tuple(head_channels))
    try:
        MATrack(MATrackConfig.from_dict(config)).load_state_dict(keep, strict=True)
    except (RuntimeError, ValueError) as exc:
        raise ConfigError(f"{src}: the compacted weights do not fit their configuration: {exc}") from exc
    return _write_compact(dst, config, keep, *_resume_point(ckpt))


def search_positions(config: dict, state: dict, search_size: int | None, search_factor: float | None
                     ) -> tuple[dict, dict]:
    """(config, state) for another search crop: ``search_size`` px at ``search_factor`` (either may stay).

    The search positional tables are sampled where the new token grid falls in the old one
    (``sample_pos_table``; the token step in frame pixels, new over old, is
    ``(factor' / size') / (factor / size)``). ``search_min_side`` scales with the factor, so the floor
    still binds below the same target side. Ours, not the paper's (it fixes one crop per model)."""
    old = MATrackConfig.from_dict(config)
    size = old.search_size if search_size is None else search_size
    factor = old.search_factor if search_factor is None else float(search_factor)
    min_side = int(round(old.search_min_side * factor / old.search_factor))
    new = old.replace(search_size=size, search_factor=factor, search_min_side=min_side)  # validates both
    step = (factor / size) / (old.search_factor / old.search_size)
    state = dict(state)
    for name, n in (("pos_search", new.layout.search), ("pos_search_o", new.layout.search_o)):
        side = int(round(n ** 0.5))
        state[name] = sample_pos_table(state[name], side, step).to(state[name].dtype)
    return new.to_dict(), state


def _resume_point(ckpt: dict) -> tuple[int, int]:
    """(stage, step) a checkpoint resumes at. A finished run (final.pt) resumes as more stage-1 steps from
    where stage 1 ended (raise `steps` in the config; the lr schedule follows the new total), then the NTC."""
    if "stage" not in ckpt and "train_config" in ckpt:
        return 1, int(ckpt.get("stage1_steps", json.loads(ckpt["train_config"]).get("steps", 0)))
    return ckpt.get("stage", 1), ckpt.get("step", 0)


def _write_compact(dst: str | Path, config: dict, state: dict, stage: int, step: int) -> Path:
    state = {k: (v.half() if v.is_floating_point() else v) for k, v in state.items()}
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".tmp")
    torch.save({"config": config, "state_dict": state, "stage": stage, "step": step}, tmp)
    tmp.replace(dst)  # atomic, as save_checkpoint
    return dst


def tail_snapshot_steps(start: int, every: int, end: int) -> list[int]:
    """The snapshot steps a tail average from ``start`` to ``end`` takes: the multiples of ``every`` in
    [start, end] (snapshots are kept at absolute multiples of ``snapshot_every``)."""
    first = -(-start // every) * every
    return list(range(first, end + 1, every))


def _tail_snapshots(out: Path, cfg: TrainConfig, upto: int) -> dict[int, Path]:
    """The snapshot files of ``cfg``'s tail average kept so far, by step (steps <= ``upto``; at ``upto == steps``
    the end point too); a missing one (a run moved without them) is an error before any further step, not at the
    end of the stage."""
    steps = tail_snapshot_steps(cfg.tail_average_from, cfg.snapshot_every, upto)
    if upto == cfg.steps and steps[-1:] != [cfg.steps]:
        steps.append(cfg.steps)
    paths = {s: out / f"snap_{s}.pt" for s in steps}
    missing = [p.name for p in paths.values() if not p.is_file()]
    if missing:
        raise ConfigError(f"tail_average_from = {cfg.tail_average_from}: snapshots {missing} are not in {out}; copy "
                          "them back or raise tail_average_from past them")
    return paths


def average_checkpoints(sources: list[str | Path], dst: str | Path) -> Path:
    """The uniform average of the weights of checkpoints of one model (a compact, resumable like
    :func:`compact_checkpoint`'s): tail averaging along one training run, or a "soup" of runs from one
    start, which often generalizes better than either end (SWA; Wortsman et al., model soups). Every
    source must have the same configuration and tensors; integer buffers (BatchNorm's batch count) come
    from the last source, and so does the resume point."""
    if len(sources) < 2:
        raise ConfigError(f"averaging needs at least two checkpoints, got {len(sources)}")
    ckpts = [read_checkpoint(src) for src in sources]
    first = ckpts[0]
    for src, ck in zip(sources[1:], ckpts[1:]):
        if ck["config"] != first["config"]:
            diff = sorted(k for k in set(ck["config"]) | set(first["config"])
                          if ck["config"].get(k) != first["config"].get(k))
            raise ConfigError(f"{src}: configuration differs from {sources[0]}'s in {diff}; only checkpoints of one "
                              "model can be averaged")
        if ck["state_dict"].keys() != first["state_dict"].keys():
            raise ConfigError(f"{src}: its tensors differ from {sources[0]}'s; only checkpoints of one model can be averaged")
    last = ckpts[-1]["state_dict"]
    state = {k: (torch.stack([ck["state_dict"][k].float() for ck in ckpts]).mean(0) if v.is_floating_point() else v)
             for k, v in last.items()}
    MATrack(MATrackConfig.from_dict(first["config"])).load_state_dict(state, strict=True)
    return _write_compact(dst, dict(first["config"]), state, *_resume_point(ckpts[-1]))


def _lr_at(cfg_lr: float, step: int, total: int, warmup: int, drop_at: float, factor: float,
           warm_from: int = 0, cycle: int = 0, cycle_low: int = 0) -> float:
    """Step schedule with a linear warm-up over ``warmup`` steps counted from ``warm_from``: 0 for a
    fresh run, the resume step when a stage resumes without optimizer state (a compact checkpoint), since
    a new AdamW has no moment estimates and a full-size first step would undo what was learned."""
    # the update taken at ``step`` ends at step + 1: in a cycle it is low when that end is among the cycle's last
    # ``cycle_low`` (a snapshot at a multiple of the cycle is then taken at a low phase's end)
    in_cycle = (step + 1) % cycle or cycle if cycle else 0
    low = step >= int(drop_at * total) or in_cycle > cycle - cycle_low
    lr = cfg_lr * (factor if low else 1.0)
    if warmup and step - warm_from < warmup:
        lr *= (step - warm_from + 1) / warmup
    return lr


def _loader(cfg: TrainConfig, mcfg, jitter: JitterConfig, batch: int, rank: int, world: int,
            start: int, seed: int):
    sources = [(build_source(s.kind, s.root, **s.options), s.weight) for s in cfg.sources]
    ds = PairDataset(sources, mcfg, jitter, seed)
    sampler = ShardedSampler(batch, rank, world, start)
    kw = {"num_workers": cfg.num_workers}
    if cfg.num_workers:
        kw.update(persistent_workers=True, prefetch_factor=4, worker_init_fn=_ignore_stop_signals)
    return iter(torch.utils.data.DataLoader(ds, batch_size=batch, sampler=sampler, **kw))


def stage1_loss(out: dict, batch: dict, cfg: TrainConfig, world: int = 1) -> tuple[torch.Tensor, dict]:
    """Loss over the visible samples. Under DDP the sum is divided by the global visible count /
    world, so the averaged gradient equals one process's on the global batch (as DETR's num_boxes)."""
    vis = batch["visible"]
    box = batch["box"]
    f = out["score_logits"].shape[-1]
    n_vis = vis.sum()
    if world > 1:
        n_vis = n_vis.clone()
        dist.all_reduce(n_vis)
        n_vis = n_vis / world
    n_vis = n_vis.clamp(min=1)
    logits = out["score_logits"].float()
    ce = (score_ce(logits, gaussian_target(box.clamp(0, 1), f)) * vis).sum() / n_vis
    pred = boxes_at_center(box, out["size_map"].float(), out["offset_map"].float())
    safe = torch.where(vis[:, None] > 0, box, torch.full_like(box, 0.5))
    siou = (siou_loss(pred, safe) * vis).sum() / n_vis
    l1 = ((pred - safe).abs().sum(1) * vis).sum() / n_vis
    loss = cfg.ce_weight * ce + cfg.siou_weight * siou + cfg.l1_weight * l1
    parts = {}
    if cfg.presence_weight:
        presence = presence_loss(logits, box, vis)
        loss = loss + cfg.presence_weight * presence
        parts["presence"] = presence.item()
    with torch.no_grad():
        iou = (box_iou_cxcywh(decode_argmax(out["score_map"].float(), out["size_map"].float(),
                                            out["offset_map"].float()), safe) * vis).sum() / n_vis
    return loss, {"ce": ce.item(), "siou": siou.item(), "l1": l1.item(), **parts, "iou": iou.item()}


class StopRequest:
    """Ctrl-C (SIGINT) or SIGTERM during training: the run ends after the step in progress as a spent
    budget ends it (``last.pt`` written, the next run resumes) instead of dying mid-step with up to
    ``checkpoint_every`` steps lost; a second signal interrupts at once. Handlers can only be set from
    the main thread, so elsewhere (a run started from a worker thread) signals act as before."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.received: int | None = None  # the first stop signal's number
        self._previous: dict = {}

    @property
    def requested(self) -> bool:
        return self.received is not None

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt(f"second {signal.Signals(signum).name}: stopping at once")
        self.received = signum
        print(f"{signal.Signals(signum).name}: stopping after this step with a checkpoint "
              "(send it again to stop at once)", flush=True)

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous = {}


def _ignore_stop_signals(worker_id: int) -> None:
    """DataLoader workers leave SIGINT/SIGTERM to the main process (a terminal's Ctrl-C or ``pkill -f``
    reaches them too): a worker killed mid-step would fail the step the main process is finishing."""
    for s in StopRequest.SIGNALS:
        signal.signal(s, signal.SIG_IGN)


def _should_stop(deadline: float, stop: StopRequest, world: int, device: torch.device | None = None) -> bool:
    """True once the wall-clock budget is spent or a stop signal came (rank 0 decides, so all ranks
    stop together)."""
    flag = torch.tensor(float(time.time() >= deadline or stop.requested), device=device)
    if world > 1:
        dist.broadcast(flag, 0)
    return bool(flag.item())


# CPU flags with native bf16 matmuls (oneDNN's AMX and AVX512-BF16 kernels). Without them bf16 autocast is
# emulated: on an AVX2 host (AMD EPYC) a 1024^2 bf16 matmul ran 60x slower than fp32 and a training
# step took 27.7 s (beside data generation) against 2.1 s in fp32; on the AMX host bf16 was the faster setting.
NATIVE_BF16_FLAGS = frozenset({"amx_bf16", "avx512_bf16"})


def cpu_flags(cpuinfo: str | Path = "/proc/cpuinfo") -> frozenset[str] | None:
    """The first CPU's feature flags, or None where they cannot be read (not Linux)."""
    flags = cpuinfo_field("flags", cpuinfo)
    return None if flags is None else frozenset(flags.split())


def use_bf16(requested: bool, device_type: str, flags: frozenset[str] | None) -> bool:
    """bf16 autocast where it was asked for and runs natively: always on a GPU, on a CPU only with one of
    NATIVE_BF16_FLAGS (unknown flags: as asked). ``bf16`` is a speed setting, so where it would be emulated the
    step runs in fp32 instead (the caller says so)."""
    if not requested or device_type != "cpu" or flags is None:
        return requested
    return bool(flags & NATIVE_BF16_FLAGS)


def _log(path: Path, record: dict) -> None:
    with open(path, "a") as fh:
        fh.write(json.dumps(record) + "\n")


def train(cfg: TrainConfig, max_steps: int | None = None) -> Path:
    """Run (or resume) both stages; returns the path of the final checkpoint (rank 0 writes it),
    or of ``last.pt`` when ``max_steps`` stopped the run early."""
    return run_training(cfg, max_steps)[0]


def run_training(cfg: TrainConfig, max_steps: int | None = None) -> tuple[Path, MATrack]:
    """:func:`train`, also returning this rank's model; SIGINT/SIGTERM stop it cleanly (:class:`StopRequest`)."""
    with StopRequest() as stop:
        return _run_training(cfg, max_steps, stop)


def _run_training(cfg: TrainConfig, max_steps: int | None, stop: StopRequest) -> tuple[Path, MATrack]:
    rank, world = _dist_setup()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mcfg = get_config(cfg.model).replace(**cfg.model_overrides) if cfg.model_overrides else get_config(cfg.model)
    torch.manual_seed(cfg.seed)
    model = MATrack(mcfg)
    device = torch.device("cuda" if cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available()) else "cpu")
    if world > 1 and device.type == "cuda":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        device = torch.device("cuda", torch.cuda.current_device())

    def on_device(batch: dict) -> dict:
        return {k: v.to(device, non_blocking=True) for k, v in batch.items()} if device.type != "cpu" else batch

    bf16 = use_bf16(cfg.bf16, device.type, cpu_flags())
    if cfg.bf16 and not bf16 and rank == 0:
        print(f"bf16 = true, but this CPU has none of {sorted(NATIVE_BF16_FLAGS)}: bf16 would be emulated "
              "(many times slower), so training runs in fp32")
    deadline = time.time() + cfg.time_budget_minutes * 60 if cfg.time_budget_minutes else math.inf
    if cfg.init_from:
        report = load_pretrained_vit(model, torch.load(cfg.init_from, map_location="cpu", weights_only=True))
        if rank == 0:
            print(f"init_from {cfg.init_from}: {len(report.missing)} missing, {len(report.unexpected)} unexpected keys")
    last = out / "last.pt"
    stage, step, opt_state = 1, 0, None
    source = last if last.is_file() else Path(cfg.resume_from) if cfg.resume_from else None
    if source is not None:
        ckpt = read_checkpoint(source)
        model.load_state_dict(ckpt["state_dict"])
        stage, step, opt_state = ckpt.get("stage", 1), ckpt.get("step", 0), ckpt.get("optimizer")
        if rank == 0:
            print(f"resuming {source}: stage {stage}, step {step}")
    elif cfg.stem_weights:
        n = model.patch_embed.load_imagenet(cfg.stem_weights)
        if rank == 0:
            print(f"stem: {n} tensors from {cfg.stem_weights}")
    model.to(device)
    (out / "train_config.json").write_text(json.dumps(cfg.to_dict(), indent=2, default=str))
    log_path = out / "log.jsonl"
    budget = max_steps if max_steps is not None else math.inf
    done = 0

    def save(tag: str, **extra) -> None:
        if rank == 0:
            save_checkpoint(out / tag, model, **extra)

    def report(record: dict) -> None:
        if rank == 0:
            _log(log_path, record)
            print(json.dumps(record), flush=True)

    # --- stage 1 ---------------------------------------------------------------------------------
    if stage == 1:
        for p in model.ntc.parameters():
            p.requires_grad_(False)
        params = [p for p in model.parameters() if p.requires_grad]
        stem_body = getattr(model.patch_embed, "body", None)
        stem_ids = {id(p) for p in stem_body.parameters()} if stem_body is not None else set()
        groups = [{"params": [p for p in params if id(p) not in stem_ids], "lr_scale": 1.0}]
        if stem_ids:
            groups.append({"params": [p for p in params if id(p) in stem_ids], "lr_scale": cfg.stem_lr_scale})
        opt = torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)
        warm_from = 0
        if opt_state:
            opt.load_state_dict(opt_state)
        else:
            warm_from = step  # fresh optimizer on resumed weights: warm up again
        net = PredictView(model)  # what DDP wraps: prediction with logits
        if world > 1:
            net = nn.parallel.DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda" else None)
        teacher = load_teacher(cfg.distill, mcfg).to(device) if cfg.distill else None
        model.train()
        batches = _loader(cfg, mcfg, cfg.jitter, cfg.batch_size, rank, world, step, cfg.seed)
        if cfg.tail_average_from:
            _tail_snapshots(out, cfg, step)
        t0, done0 = time.time(), done
        while step < cfg.steps and done < budget and not _should_stop(deadline, stop, world, device):
            lr = _lr_at(cfg.lr, step, cfg.steps, cfg.warmup_steps, cfg.lr_drop_fraction, cfg.lr_drop_factor,
                        warm_from, cfg.lr_cycle_steps, cfg.lr_cycle_low_steps)
            for g in opt.param_groups:
                g["lr"] = lr * g.get("lr_scale", 1.0)
            batch = on_device(next(batches))
            # bf16 autocast on either device where it is native (use_bf16)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
                pred = net(batch["template_static"], batch["template_dynamic"], batch["search"])
            loss, parts = stage1_loss(pred, batch, cfg, world)
            if teacher is not None:
                with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
                    teacher_pred = teacher.predict(batch["template_static"], batch["template_dynamic"], batch["search"])
                extra, extra_parts = distill_loss(pred, teacher_pred, batch, cfg.distill)
                loss, parts = loss + extra, {**parts, **extra_parts}
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            step += 1
            done += 1
            if step % cfg.log_every == 0 or step == 1:
                report({"stage": 1, "step": step, "loss": _global_mean(loss.detach(), world), "lr": lr,
                        "sec_per_step": (time.time() - t0) / (done - done0), **parts})
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                save("last.pt", stage=1, step=step, optimizer=opt.state_dict())
            keep_end = cfg.tail_average_from and step == cfg.steps  # the tail average's last point
            if cfg.snapshot_every and (step % cfg.snapshot_every == 0 or keep_end) and rank == 0:
                state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
                _write_compact(out / f"snap_{step}.pt", model.config.to_dict(), state, 1, step)
        if step < cfg.steps:
            save("last.pt", stage=1, step=step, optimizer=opt.state_dict())
            return out / "last.pt", model
        if cfg.tail_average_from:  # SWA: the average of the tail's snapshots replaces the end point
            tail = out / "tail_average.pt"
            if world > 1:
                dist.barrier()  # rank 0 wrote the snapshots
            if rank == 0:
                members = _tail_snapshots(out, cfg, cfg.steps)
                average_checkpoints(list(members.values()), tail)
                report({"stage": 1, "step": cfg.steps, "tail_average": list(members)})
            if world > 1:
                dist.barrier()
            model.load_state_dict(read_checkpoint(tail)["state_dict"])
        stage, step, opt_state = 2, 0, None
        for p in model.ntc.parameters():
            p.requires_grad_(True)
        save("stage1.pt", stage=1, step=cfg.steps)  # its resume point: averaged last, the run goes on to the NTC stage
        save("last.pt", stage=2, step=0)

    # --- stage 2: NTC only, the rest frozen (DESIGN.md section 2) ---------------------------------
    nc = cfg.ntc
    for name, p in model.named_parameters():
        p.requires_grad_(name.startswith("ntc."))
    if nc.steps:
        params = list(model.ntc.parameters())
        opt = torch.optim.AdamW(params, lr=nc.lr, weight_decay=cfg.weight_decay)
        if opt_state:
            opt.load_state_dict(opt_state)
        conf_net = ConfidenceView(model)
        if world > 1:
            conf_net = nn.parallel.DistributedDataParallel(
                conf_net, device_ids=[device.index] if device.type == "cuda" else None)
        model.eval()
        model.ntc.train()
        jit = dataclasses.replace(cfg.jitter, negative_probability=nc.negative_probability)
        batches = _loader(cfg, mcfg, jit, nc.batch_size, rank, world, step, cfg.seed + 7919)
        t0, done0 = time.time(), done
        while step < nc.steps and done < budget and not _should_stop(deadline, stop, world, device):
            batch = on_device(next(batches))
            with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
                pred = model.predict(batch["template_static"], batch["template_dynamic"], batch["search"])
            box = decode_argmax(pred["score_map"].float(), pred["size_map"].float(), pred["offset_map"].float())
            iou = box_iou_cxcywh(box, batch["box"])
            label = ((iou >= nc.iou_threshold) & (batch["visible"] > 0)).float()
            conf = conf_net(pred["search_tokens"].float(), pred["dynamic_tokens"].float())[:, 0]
            loss = nn.functional.binary_cross_entropy(conf.clamp(1e-6, 1 - 1e-6), label)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            done += 1
            if step % cfg.log_every == 0 or step == 1:
                acc = ((conf > 0.5).float() == label).float().mean()
                report({"stage": 2, "step": step, "loss": _global_mean(loss.detach(), world),
                        "positive": _global_mean(label.mean(), world), "accuracy": _global_mean(acc, world),
                        "sec_per_step": (time.time() - t0) / (done - done0)})
            if step % cfg.checkpoint_every == 0 or step == nc.steps:
                save("last.pt", stage=2, step=step, optimizer=opt.state_dict())
        if step < nc.steps:
            save("last.pt", stage=2, step=step, optimizer=opt.state_dict())
            return out / "last.pt", model
    model.eval()
    save("final.pt", train_config=json.dumps(cfg.to_dict(), default=str), stage1_steps=cfg.steps)
    if world > 1:
        dist.barrier()
    return out / "final.pt", model
