"""Dataset readers: a root folder in, ``Sequence`` objects out. No path files, no downloads.

Layouts (DESIGN.md section 4):
- ``uavdark135``, ``nat2021``, ``nat2021l``, ``darktrack2021``: ``data_seq/<seq>/*.jpg`` + ``anno/<seq>.txt``
  (comma x,y,w,h; NaN allowed). The synthetic night set is written in this layout too.
- ``otb``: ``<seq>/img/*.jpg`` + ``<seq>/groundtruth_rect.txt`` (tab, comma or space); a root that is
  itself one sequence folder also works. Boxes are read as written (OTB's 1-based pixels), as
  pysot-toolkit does; the tracker starts from the first box, so the offset does not matter.
- ``vot``: ``<seq>/*.jpg`` (or ``<seq>/color/*.jpg``) + ``<seq>/groundtruth.txt`` with 8-value polygons
  (or 4-value boxes); a polygon becomes its axis-aligned bounding box (min/max corners).
- ``lasot``: ``<class>/<class>-<n>/img/*.jpg`` + ``groundtruth.txt``, ``full_occlusion.txt``, ``out_of_view.txt``.
- ``got10k``: ``<seq>/*.jpg`` + ``groundtruth.txt`` (+ ``absence.label``), e.g. GOT-10k's ``val/`` folder.
- ``trackingnet``: ``TRAIN_k|TEST/frames/<seq>/<i>.jpg`` + ``TRAIN_k|TEST/anno/<seq>.txt``.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DatasetError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")


@dataclass
class Sequence:
    """One tracking sequence: ``name``, ``frames`` (paths), ``ground_truth`` (N, 4) x, y, w, h and
    ``visible`` (N,) bools (False where the target is absent, occluded or out of view)."""

    name: str
    frames: list[str]
    ground_truth: np.ndarray
    visible: np.ndarray

    def __post_init__(self) -> None:
        self.ground_truth = np.asarray(self.ground_truth, np.float64).reshape(-1, 4)
        self.visible = np.asarray(self.visible, bool).reshape(-1)
        n = len(self.frames)
        if self.ground_truth.shape[0] != n or self.visible.shape[0] != n:
            raise DatasetError(
                f"sequence {self.name!r}: {n} frames but {self.ground_truth.shape[0]} boxes and "
                f"{self.visible.shape[0]} visibility flags; they must match"
            )

    def valid_mask(self) -> np.ndarray:
        gt = self.ground_truth
        with np.errstate(invalid="ignore"):
            return self.visible & np.isfinite(gt).all(1) & (gt[:, 2] > 0) & (gt[:, 3] > 0)

    def __len__(self) -> int:
        return len(self.frames)


def read_boxes(path: Path, values: int = 4) -> np.ndarray:
    """Rows of numbers split by comma, tab or spaces; 'NaN' allowed; blank lines skipped."""
    rows = []
    for k, line in enumerate(Path(path).read_text().splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        parts = [p for p in re.split(r"[,\t ]+", line) if p]
        try:
            nums = [float(p) for p in parts]
        except ValueError as exc:
            raise DatasetError(f"{path}:{k}: expected numbers, got {line!r}") from exc
        if len(nums) not in (values, 4, 8):
            raise DatasetError(f"{path}:{k}: expected 4 or 8 values, got {len(nums)}")
        rows.append(nums)
    if not rows:
        raise DatasetError(f"{path} holds no boxes")
    width = max(len(r) for r in rows)
    return np.array([r + [np.nan] * (width - len(r)) for r in rows], np.float64)


def polygon_to_box(poly: np.ndarray) -> np.ndarray:
    """(N, 8) VOT polygons -> (N, 4) axis-aligned x, y, w, h (min/max of the corners)."""
    xs, ys = poly[:, 0::2], poly[:, 1::2]
    x0, y0 = xs.min(1), ys.min(1)
    return np.stack([x0, y0, xs.max(1) - x0, ys.max(1) - y0], 1)


def _images(folder: Path) -> list[str]:
    return [str(p) for p in sorted(folder.iterdir()) if p.suffix.lower() in IMAGE_SUFFIXES]


def _numeric_images(folder: Path) -> list[str]:
    files = [p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES]
    return [str(p) for p in sorted(files, key=lambda p: int(re.sub(r"\D", "", p.stem) or 0))]


def _require_dir(path: Path, what: str) -> None:
    if not path.is_dir():
        raise DatasetError(f"expected {what} at {path}, but it is not a folder")


def _trim(name: str, frames: list[str], gt: np.ndarray, vis: np.ndarray | None = None) -> Sequence:
    if not frames:
        raise DatasetError(f"sequence {name!r} has no image files ({', '.join(IMAGE_SUFFIXES)})")
    if gt.shape[1] == 8:
        gt = polygon_to_box(gt)
    if len(frames) != len(gt):
        raise DatasetError(f"sequence {name!r}: {len(frames)} frames but {len(gt)} ground-truth lines")
    vis = np.ones(len(gt), bool) if vis is None else vis
    with np.errstate(invalid="ignore"):
        vis = vis & np.isfinite(gt).all(1) & (gt[:, 2] > 0) & (gt[:, 3] > 0)
    return Sequence(name, frames, gt[:, :4], vis)


def read_uavdark(root: str | Path) -> Iterator[Sequence]:
    root = Path(root)
    _require_dir(root / "data_seq", "the frames folder data_seq/ (UAVDark135/NAT2021 layout)")
    _require_dir(root / "anno", "the annotation folder anno/ (UAVDark135/NAT2021 layout)")
    names = sorted(p.name for p in (root / "data_seq").iterdir() if p.is_dir())
    if not names:
        raise DatasetError(f"{root / 'data_seq'} holds no sequence folders")
    for name in names:
        anno = root / "anno" / f"{name}.txt"
        if not anno.is_file():
            raise DatasetError(f"sequence {name!r} has frames but no annotation file {anno}")
        yield _trim(name, _images(root / "data_seq" / name), read_boxes(anno))


def read_otb(root: str | Path) -> Iterator[Sequence]:
    root = Path(root)
    folders = [root] if (root / "img").is_dir() else sorted(p for p in root.iterdir() if (p / "img").is_dir())
    if not folders:
        raise DatasetError(f"{root} is not an OTB folder: expected <seq>/img/*.jpg and <seq>/groundtruth_rect.txt")
    for folder in folders:
        gt_path = folder / "groundtruth_rect.txt"
        if not gt_path.is_file():
            raise DatasetError(f"OTB sequence {folder.name!r} lacks {gt_path}")
        gt = read_boxes(gt_path)
        frames = _images(folder / "img")[: len(gt)]  # OTB ships a few sequences with extra frames
        yield _trim(folder.name, frames, gt)


def read_vot(root: str | Path) -> Iterator[Sequence]:
    root = Path(root)
    folders = sorted(p for p in root.iterdir() if (p / "groundtruth.txt").is_file()) if root.is_dir() else []
    if not folders:
        raise DatasetError(f"{root} is not a VOT folder: expected <seq>/groundtruth.txt beside the frames")
    for folder in folders:
        img_dir = folder / "color" if (folder / "color").is_dir() else folder
        yield _trim(folder.name, _images(img_dir), read_boxes(folder / "groundtruth.txt", 8))


def _flags(path: Path, n: int) -> np.ndarray:
    if not path.is_file():
        return np.zeros(n, bool)
    vals = [int(float(v)) for v in re.split(r"[,\s]+", path.read_text().strip()) if v]
    return np.array(vals[:n] + [0] * (n - len(vals)), bool)


def read_lasot(root: str | Path) -> Iterator[Sequence]:
    root = Path(root)
    seqs = sorted(p for p in root.glob("*/*") if (p / "img").is_dir() and (p / "groundtruth.txt").is_file())
    if not seqs:
        raise DatasetError(f"{root} is not a LaSOT folder: expected <class>/<class>-<n>/img and groundtruth.txt")
    for folder in seqs:
        gt = read_boxes(folder / "groundtruth.txt")
        hidden = _flags(folder / "full_occlusion.txt", len(gt)) | _flags(folder / "out_of_view.txt", len(gt))
        yield _trim(folder.name, _images(folder / "img"), gt, ~hidden)


def read_got10k(root: str | Path) -> Iterator[Sequence]:
    root = Path(root)
    seqs = sorted(p for p in root.iterdir() if (p / "groundtruth.txt").is_file()) if root.is_dir() else []
    if not seqs:
        raise DatasetError(f"{root} is not a GOT-10k split: expected <seq>/groundtruth.txt beside the frames")
    for folder in seqs:
        gt = read_boxes(folder / "groundtruth.txt")
        absent = _flags(folder / "absence.label", len(gt))
        frames = _images(folder)
        yield _trim(folder.name, frames, gt, ~absent)


def read_trackingnet(root: str | Path) -> Iterator[Sequence]:
    root = Path(root)
    chunks = sorted(p for p in root.iterdir() if (p / "anno").is_dir() and (p / "frames").is_dir()) if root.is_dir() else []
    if not chunks:
        raise DatasetError(f"{root} is not a TrackingNet folder: expected TRAIN_k/frames and TRAIN_k/anno")
    for chunk in chunks:
        for anno in sorted((chunk / "anno").glob("*.txt")):
            frames = _numeric_images(chunk / "frames" / anno.stem)
            yield _trim(anno.stem, frames, read_boxes(anno))


READERS = {
    "uavdark135": read_uavdark, "nat2021": read_uavdark, "nat2021l": read_uavdark,
    "darktrack2021": read_uavdark, "synthetic": read_uavdark, "otb": read_otb, "vot": read_vot,
    "lasot": read_lasot, "got10k": read_got10k, "trackingnet": read_trackingnet,
}


def restart_segments(seq: Sequence, restarts: int, max_start_fraction: float = 0.5) -> list[Sequence]:
    """OTB's temporal robustness evaluation (TRE), in our reading: ``restarts`` runs of the tracker
    on one sequence, each started on a later frame and run to the end. The nominal starts are spread
    evenly over the first ``max_start_fraction`` of the sequence (OTB spreads 20 over all of it; we keep
    every segment at least half the sequence long so none is a trivial few frames), each moved forward
    to the next frame with a valid box. One tracking run is chaotic (a 1e-6 change in the numbers can
    flip a sequence); the mean over restarts is a steadier read of the same frames. Segment names are
    ``<seq>@<start>`` (0-based start frame); ``restarts=1`` is OPE, the sequence itself."""
    if not isinstance(restarts, int) or restarts < 1:
        raise DatasetError(f"restarts must be an int >= 1, got {restarts!r}")
    if not 0 <= max_start_fraction < 1:
        raise DatasetError(f"max_start_fraction must be in [0, 1), got {max_start_fraction!r}")
    if restarts == 1:
        return [seq]
    valid = np.flatnonzero(seq.valid_mask())
    last = int(max_start_fraction * (len(seq) - 1))
    starts: list[int] = []
    for nominal in np.linspace(0, last, restarts).round().astype(int):
        after = valid[valid >= nominal]
        if len(after) and after[0] < len(seq) - 1 and int(after[0]) not in starts:  # >= 2 frames to track
            starts.append(int(after[0]))
    return [Sequence(f"{seq.name}@{k}", seq.frames[k:], seq.ground_truth[k:], seq.visible[k:]) for k in starts]


def load_dataset(name: str, root: str | Path, sequences: list[str] | None = None) -> list[Sequence]:
    """All sequences of a dataset (optionally only those named in ``sequences``)."""
    key = name.lower().replace("-", "").replace("_", "")
    if key not in READERS:
        raise DatasetError(f"unknown dataset {name!r}; expected one of {sorted(READERS)}")
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"dataset root {root} does not exist or is not a folder")
    seqs = list(READERS[key](root))
    if sequences:
        wanted = set(sequences)
        missing = sorted(wanted - {s.name for s in seqs})
        if missing:
            raise DatasetError(f"sequences not found in {root}: {missing}")
        seqs = [s for s in seqs if s.name in wanted]
    return seqs
