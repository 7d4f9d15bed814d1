"""The loop behind ``matrack-rt track`` and ``demo``: frames in, boxes (and MAVLink status) out.

One line ``x,y,w,h`` is written per source frame and flushed, so whatever stops the run (Ctrl-C,
a broken stream, a full disk) leaves the rows written so far complete on disk. Frames where no
target is being tracked (before a ground station's start command, after its stop) are written as
``0,0,0,0`` (OTB's "not in view"); a frame that does not decode is skipped and counted, and its row
repeats the last box.

Exit codes (:class:`ExitCode`): 0 all frames tracked; 2 bad arguments or input refused at the
start; 3 the output could not be written (stopped); 4 the source stopped for good (a stream that
gave up reconnecting, a video whose frames stopped decoding); 5 finished, but damaged frames were
skipped; 6 finished, but the MAVLink ground station went silent or sends failed; 130 interrupted.
"""

from __future__ import annotations

import enum
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import MATrackError
from .video import SourceError


class ExitCode(enum.IntEnum):
    OK = 0
    USAGE = 2
    OUTPUT_ERROR = 3
    SOURCE_ERROR = 4
    FRAMES_SKIPPED = 5
    LINK_ERROR = 6
    INTERRUPTED = 130


class OutputError(MATrackError, OSError):
    """An output file or video that cannot be written."""


NOT_TRACKING = (0.0, 0.0, 0.0, 0.0)


@dataclass
class TrackSummary:
    frames: int = 0            # source frames seen (rows written)
    tracked: int = 0           # frames the tracker ran on
    seconds: float = 0.0       # tracker time over those frames
    skipped: list[int] = field(default_factory=list)  # damaged frames
    dropped: int = 0           # live frames never taken (tracker busy)
    lost_frames: int = 0
    template_updates: int = 0
    inits: int = 0
    stop_reason: str = ""
    exit_code: ExitCode = ExitCode.OK
    boxes: list = field(default_factory=list)

    @property
    def fps(self) -> float:
        return self.tracked / self.seconds if self.seconds else float("nan")

    def line(self) -> str:
        parts = [f"tracked {self.tracked} of {self.frames} frames at {self.fps:.1f} FPS (tracker only)",
                 f"{self.lost_frames} lost", f"{self.template_updates} template updates"]
        if self.skipped:
            parts.append(f"{len(self.skipped)} damaged frames skipped (first: {self.skipped[0]})")
        if self.dropped:
            parts.append(f"{self.dropped} live frames dropped (tracker slower than the stream)")
        return ", ".join(parts)


def draw(frame: np.ndarray, box, ok: bool, text: str) -> np.ndarray:
    x, y, w, h = box
    colour = (0, 255, 0) if ok else (0, 0, 255)
    if w > 0 and h > 0:
        cv2.rectangle(frame, (int(round(x)), int(round(y))), (int(round(x + w)), int(round(y + h))), colour, 2)
    cv2.putText(frame, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return frame


def check_writable(path: Path) -> None:
    """Refuse an output that cannot be written, without touching an existing file."""
    if path.is_dir():
        raise OutputError(f"cannot write boxes file {path}: it is a folder")
    if path.exists():
        if not os.access(path, os.W_OK):
            raise OutputError(f"cannot write boxes file {path}: permission denied")
        return
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise OutputError(f"cannot write boxes file {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise OutputError(f"cannot write boxes file {path}: folder {parent} is not writable")


def open_boxes_file(path: Path | None):
    if path is None:
        return None
    try:
        return open(path, "w")
    except OSError as exc:
        raise OutputError(f"cannot write boxes file {path}: {exc.strerror or exc}") from exc


def write_row(fh, path: Path | None, text: str, rows_before: int) -> None:
    """One output line, flushed: a run stopped later keeps every row written so far."""
    if fh is None:
        return
    try:
        fh.write(text + "\n")
        fh.flush()
    except OSError as exc:
        raise OutputError(f"writing {path} failed after {rows_before} rows: {exc.strerror or exc}") from exc


def open_video(path: Path, fps: float, first: np.ndarray):
    """The annotated video's writer, sized on the first frame."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create {path.parent}: {exc.strerror or exc}") from exc
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (first.shape[1], first.shape[0]))
    if not writer.isOpened():
        raise OutputError(f"cannot write video {path} (is the folder writable, the suffix .mp4?)")
    return writer


def ended_by(exc: BaseException) -> tuple[str, ExitCode]:
    """Why a run stopped early, and its exit code (the rows written so far stay complete)."""
    if isinstance(exc, KeyboardInterrupt):
        return "interrupted: keeping what was written", ExitCode.INTERRUPTED
    return str(exc), ExitCode.OUTPUT_ERROR if isinstance(exc, OutputError) else ExitCode.SOURCE_ERROR


def close_outputs(s: TrackSummary, bar, fh, path: Path | None, writer, source) -> None:
    bar.close()
    if fh:
        try:
            fh.close()
        except OSError as exc:
            if s.exit_code == ExitCode.OK:
                s.stop_reason, s.exit_code = f"closing {path} failed: {exc}", ExitCode.OUTPUT_ERROR
    if writer is not None:
        writer.release()
    s.dropped = getattr(source, "dropped", 0)


def run_track(tracker, source, box=None, out_txt: Path | None = None, video: Path | None = None,
              progress: bool = True, link=None, max_frames: int | None = None) -> TrackSummary:
    """Track ``source`` (an iterable of :class:`matrack_rt.video.Frame`). With ``box`` tracking
    starts on the first good frame; with a MAVLink ``link`` it starts when the ground station says.
    Errors of the output or the source end the run with the matching exit code, never a traceback."""
    from tqdm import tqdm

    fh = open_boxes_file(out_txt)
    s = TrackSummary()
    writer = None
    tracking, mode, cur, pending_box, frame_size = False, 0, NOT_TRACKING, box, None
    ok = True
    bar = tqdm(total=len(source) or None, unit="frame", disable=not progress)
    try:
        for item in source:
            if max_frames is not None and s.frames >= max_frames:
                break
            img = item.image
            if img is not None:
                frame_size = (img.shape[1], img.shape[0])
            state = "idle"
            if link is not None and frame_size is not None:
                link.heartbeat()
                for cmd in link.poll(frame_size):
                    if cmd.action == "start":
                        pending_box, mode = cmd.box, cmd.mode
                    elif cmd.action == "stop":
                        tracking, pending_box, cur = False, None, NOT_TRACKING
            text = ""
            if img is None:
                s.skipped.append(item.index)
                state = "error" if tracking else "idle"
                text = item.problem
            elif pending_box is not None:
                t0 = time.perf_counter()
                tracker.init(img, pending_box)
                s.seconds += time.perf_counter() - t0
                cur, ok, tracking, pending_box = tuple(float(v) for v in tracker.last_result.box), True, True, None
                s.inits += 1
                state, text = "active", "init"
            elif tracking:
                t0 = time.perf_counter()
                r = tracker.track(img)
                s.seconds += time.perf_counter() - t0
                s.tracked += 1
                cur, ok = r.box, r.ok
                s.lost_frames += not ok
                s.template_updates += r.template_updated
                state = "active" if ok else "idle"
                text = f"score {r.score:.2f}" + (" lost" if not ok else "")
            if link is not None and frame_size is not None:
                link.status(state, cur if tracking else None, mode, frame_size)
            row = cur if tracking else NOT_TRACKING
            s.boxes.append(row)
            s.frames += 1
            write_row(fh, out_txt, ",".join(f"{v:.2f}" for v in row), s.frames - 1)
            if video and img is not None:
                writer = writer or open_video(video, source.fps, img)
                writer.write(draw(img.copy(), row, ok, text))
            bar.update()
            if s.tracked:
                bar.set_postfix(fps=f"{s.fps:.1f}", dropped=getattr(source, "dropped", 0))
    except (KeyboardInterrupt, OutputError, SourceError) as exc:
        s.stop_reason, s.exit_code = ended_by(exc)
    finally:
        close_outputs(s, bar, fh, out_txt, writer, source)
    if s.exit_code == ExitCode.OK:
        if s.skipped:
            s.exit_code = ExitCode.FRAMES_SKIPPED
        elif link is not None and (link.link_lost or link.send_errors):
            s.exit_code = ExitCode.LINK_ERROR
            s.stop_reason = (f"MAVLink: the ground station on {link.url} went silent" if link.link_lost
                             else f"MAVLink: {link.send_errors} messages could not be sent to {link.url}")
    if s.stop_reason:
        print(f"matrack-rt track: {s.stop_reason}", file=sys.stderr)
    return s


MOT_HEADER = "frame,id,x,y,w,h,score,ok"


def draw_targets(frame: np.ndarray, results: dict) -> np.ndarray:
    """Every target's box with its id above it (green while tracked, red while lost)."""
    for target_id, r in results.items():
        x, y, w, h = r.box
        colour = (0, 255, 0) if r.ok else (0, 0, 255)
        cv2.rectangle(frame, (int(round(x)), int(round(y))), (int(round(x + w)), int(round(y + h))), colour, 2)
        cv2.putText(frame, str(target_id), (int(round(x)), max(int(round(y)) - 4, 10)), cv2.FONT_HERSHEY_SIMPLEX,
                    0.5, colour, 1, cv2.LINE_AA)
    return frame


def run_track_many(multi, source, boxes, out_csv: Path | None = None, video: Path | None = None,
                   progress: bool = True, max_frames: int | None = None) -> TrackSummary:
    """Track every box of ``boxes`` (added on the first good frame) through ``source`` with a
    :class:`~matrack_rt.MultiTracker`. ``out_csv``: MOTChallenge-style rows ``frame,id,x,y,w,h,score,ok`` (frame
    1-based, one row per target and frame, the init frame's score 1), flushed per frame; exit codes as
    :func:`run_track`. A damaged frame is skipped and counted and writes no rows."""
    from tqdm import tqdm

    fh = open_boxes_file(out_csv)
    s = TrackSummary()
    writer = None
    bar = tqdm(total=len(source) or None, unit="frame", disable=not progress)
    try:
        write_row(fh, out_csv, MOT_HEADER, 0)
        for item in source:
            if max_frames is not None and s.frames >= max_frames:
                break
            img = item.image
            s.frames += 1
            if img is None:
                s.skipped.append(item.index)
                bar.update()
                continue
            t0 = time.perf_counter()
            if not multi.targets:
                for box in boxes:
                    multi.add(img, box)
                results = multi.last_results
                s.inits += 1
            else:
                results = multi.track(img)
                s.tracked += 1
                s.lost_frames += sum(not r.ok for r in results.values())
                s.template_updates += sum(r.template_updated for r in results.values())
            s.seconds += time.perf_counter() - t0
            lines = [f"{s.frames},{i}," + ",".join(f"{v:.2f}" for v in r.box) + f",{r.score:.4f},{int(r.ok)}"
                     for i, r in results.items()]
            write_row(fh, out_csv, "\n".join(lines), s.frames - 1)
            if video:
                writer = writer or open_video(video, source.fps, img)
                writer.write(draw_targets(img.copy(), results))
            bar.update()
            if s.tracked:
                bar.set_postfix(fps=f"{s.fps:.1f}", targets=len(results))
    except (KeyboardInterrupt, OutputError, SourceError) as exc:
        s.stop_reason, s.exit_code = ended_by(exc)
    finally:
        close_outputs(s, bar, fh, out_csv, writer, source)
    if s.exit_code == ExitCode.OK and s.skipped:
        s.exit_code = ExitCode.FRAMES_SKIPPED
    if s.stop_reason:
        print(f"matrack-rt track: {s.stop_reason}", file=sys.stderr)
    return s
