"""Sources and damaged input for `matrack-rt track`: every file frame kept, damaged frames skipped and
counted, live streams on the latest-frame policy with reconnects, unwritable outputs; each with
its message, exit code and the rows on disk."""

import errno
import functools
import http.server
import threading
import time

import cv2
import numpy as np
import pytest

from matrack_rt.cli import main
from matrack_rt.track_loop import ExitCode, run_track
from matrack_rt.video import FileSource, LiveSource, SourceError, is_live_source

W, H = 160, 120


def frames(n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        f = rng.integers(0, 60, (H, W, 3), dtype=np.uint8)
        x = 40 + 2 * i
        f[50:70, x:x + 20] = (200, 180, 90)  # a moving bright block
        out.append(f)
    return out


def write_video(path, imgs, fourcc="MJPG", fps=30):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (W, H))
    for f in imgs:
        w.write(f)
    w.release()
    return path


def corrupt_mjpeg_frames(path, which):
    """Overwrite the JPEG data of the given frames of an MJPG AVI with noise (headers intact)."""
    data = bytearray(path.read_bytes())
    soi = [i for i in range(len(data) - 1) if data[i] == 0xFF and data[i + 1] == 0xD8]
    rng = np.random.default_rng(0)
    for k in which:
        a, b = soi[k], soi[k + 1] - 8
        data[a:b] = rng.integers(0, 256, b - a, dtype=np.uint8).tobytes()
    path.write_bytes(bytes(data))


def rows(path):
    return [tuple(float(v) for v in line.split(",")) for line in path.read_text().splitlines()]


@pytest.mark.parametrize("source, live", [("rtsp://cam/stream", True), ("http://127.0.0.1/x.mp4", True),
                                          ("0", True), ("clip.mp4", False), ("frames/", False)])
def test_live_sources_are_urls_and_cameras(source, live):
    assert is_live_source(source) is live


def test_video_with_undecodable_middle_frames_skips_and_counts(tmp_path, micro_export, capsys):
    _, g1 = micro_export
    video = write_video(tmp_path / "in.avi", frames(30))
    corrupt_mjpeg_frames(video, [10, 11, 12])
    out = tmp_path / "b.txt"
    rc = main(["track", str(video), "--box", "40,50,20,20", "--model", str(g1), "--out", str(out), "--quiet"])
    assert rc == ExitCode.FRAMES_SKIPPED
    captured = capsys.readouterr().out
    assert "3 damaged frames skipped (first: 10)" in captured and "tracked 26 of 30 frames" in captured
    r = rows(out)
    assert len(r) == 30 and r[10] == r[9] == r[12]  # skipped frames repeat the last box


def test_video_that_stops_decoding_stops_with_exit_4(tmp_path, micro_export, capsys):
    _, g1 = micro_export
    video = write_video(tmp_path / "in.avi", frames(60))
    corrupt_mjpeg_frames(video, range(20, 59))
    out = tmp_path / "b.txt"
    rc = main(["track", str(video), "--box", "40,50,20,20", "--model", str(g1), "--out", str(out), "--quiet"])
    assert rc == ExitCode.SOURCE_ERROR
    assert "frames in a row do not decode (from frame 20 of 60)" in capsys.readouterr().err
    r = rows(out)
    assert 20 <= len(r) < 60 and all(len(x) == 4 for x in r)  # complete rows up to the stop


def test_folder_with_an_unreadable_image(tmp_path, micro_export, capsys):
    _, g1 = micro_export
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(frames(8)):
        cv2.imwrite(str(folder / f"{i:04d}.png"), f)
    (folder / "0004.png").write_bytes(b"\x89PNG broken")
    out = tmp_path / "b.txt"
    rc = main(["track", str(folder), "--box", "40,50,20,20", "--model", str(g1), "--out", str(out), "--quiet"])
    assert rc == ExitCode.FRAMES_SKIPPED
    assert "1 damaged frames skipped (first: 4)" in capsys.readouterr().out
    assert len(rows(out)) == 8


@pytest.mark.parametrize("target, message", [
    ("{tmp}/no/such/dir/b.txt", "does not exist"),
    ("{tmp}", "it is a folder"),
])
def test_unwritable_output_is_refused_before_tracking(tmp_path, micro_export, capsys, target, message):
    _, g1 = micro_export
    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "0000.png"), frames(1)[0])
    rc = main(["track", str(folder), "--box", "40,50,20,20", "--model", str(g1),
               "--out", target.format(tmp=tmp_path), "--quiet"])
    assert rc == ExitCode.OUTPUT_ERROR and message in capsys.readouterr().err


def test_a_bad_source_leaves_an_existing_boxes_file_alone(tmp_path, micro_export):
    _, g1 = micro_export
    out = tmp_path / "b.txt"
    out.write_text("1,2,3,4\n")
    rc = main(["track", str(tmp_path / "missing.mp4"), "--box", "1,2,3,4", "--model", str(g1), "--out", str(out)])
    assert rc == ExitCode.USAGE and out.read_text() == "1,2,3,4\n"


class FailingFile:
    """A boxes file whose disk fills up after ``ok_rows`` rows."""

    def __init__(self, path, ok_rows):
        self.fh, self.left = open(path, "w"), ok_rows

    def write(self, text):
        if self.left == 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.left -= 1
        self.fh.write(text)

    def flush(self):
        self.fh.flush()

    def close(self):
        self.fh.close()


class ListSource:
    live, dropped, fps = False, 0, 30.0

    def __init__(self, imgs):
        self.imgs = imgs

    def __len__(self):
        return len(self.imgs)

    def __iter__(self):
        from matrack_rt.video import Frame

        return (Frame(i, f) for i, f in enumerate(self.imgs))


def test_disk_full_mid_run_keeps_the_rows_written(tmp_path, micro_export, monkeypatch, capsys):
    from matrack_rt import Tracker

    _, g1 = micro_export
    out = tmp_path / "b.txt"
    monkeypatch.setattr("matrack_rt.track_loop.open_boxes_file", lambda p: FailingFile(p, 5))
    s = run_track(Tracker(str(g1)), ListSource(frames(12)), (40, 50, 20, 20), out, progress=False)
    assert s.exit_code == ExitCode.OUTPUT_ERROR
    assert "failed after 5 rows: No space left on device" in capsys.readouterr().err
    r = out.read_text()
    assert r.endswith("\n") and len(r.splitlines()) == 5 and all(len(x.split(",")) == 4 for x in r.splitlines())


@pytest.fixture
def http_clip(tmp_path):
    """A real encoded clip (Motion-JPEG AVI: streams without seeking, unlike an MP4 whose index sits
    at the end) served over HTTP on 127.0.0.1 (loopback only)."""
    write_video(tmp_path / "clip.avi", frames(150))

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args):
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Quiet, directory=str(tmp_path)))
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{srv.server_address[1]}/clip.avi"
    srv.shutdown()
    srv.server_close()


def test_live_stream_with_a_slow_tracker_drops_frames_and_never_queues(http_clip):
    src = LiveSource(http_clip, reconnect_attempts=0)
    taken, backlog = [], []
    with pytest.raises(SourceError, match="gave up after 0 reconnect attempts"):
        for frame in src:
            taken.append(frame.index)
            backlog.append(src._read - src._taken - src.dropped)
            time.sleep(0.02)  # an artificially slow tracker
    assert src._read == 150  # the reader saw every frame of the stream
    assert src.dropped > 0 and len(taken) + src.dropped == 150
    assert taken == sorted(taken) and max(backlog) <= 1  # the newest frame only, never a queue


def test_cli_live_stream_counts_dropped_frames(http_clip, micro_export, tmp_path, capsys, monkeypatch):
    import matrack_rt.tracker as tracker_mod

    _, g1 = micro_export
    slow = tracker_mod.Tracker.track

    def slow_track(self, frame):
        time.sleep(0.02)
        return slow(self, frame)

    monkeypatch.setattr(tracker_mod.Tracker, "track", slow_track)
    out = tmp_path / "b.txt"
    rc = main(["track", http_clip, "--box", "40,50,20,20", "--model", str(g1), "--out", str(out),
               "--reconnect", "0", "--quiet"])
    cap = capsys.readouterr()
    assert rc == ExitCode.SOURCE_ERROR and "stopped delivering frames" in cap.err
    assert "live frames dropped" in cap.out
    n = len(rows(out))
    assert 1 < n < 150


class FlakyCapture:
    """A capture that delivers ``good`` frames and then fails, for reconnect tests."""

    def __init__(self, good, opened=True):
        self.left, self.opened = good, opened

    def isOpened(self):  # noqa: N802 - OpenCV's spelling
        return self.opened

    def get(self, prop):
        return 25.0

    def read(self):
        if self.left <= 0:
            return False, None
        self.left -= 1
        return True, np.zeros((H, W, 3), np.uint8)

    def release(self):
        pass


def test_live_source_reconnects_with_backoff_then_gives_up():
    opens = []

    def opener(url):
        opens.append(time.monotonic())
        return FlakyCapture(3 if len(opens) <= 2 else 0, opened=len(opens) <= 2)

    src = LiveSource("rtsp://cam", reconnect_attempts=3, backoff_s=0.05, opener=opener)
    got = []
    with pytest.raises(SourceError, match="gave up after 3 reconnect attempts"):
        for f in src:
            got.append(f.index)
            time.sleep(0.001)
    # open 1 and 2 deliver 3 frames each; 3, 4 and 5 fail: 3 failed attempts in a row
    assert len(opens) == 5 and src.reconnects == 4
    gaps = np.diff(opens)
    assert gaps[0] >= 0.04 and gaps[1] >= 0.04 and gaps[2] >= 0.09 and gaps[3] >= 0.19  # back-off doubles
    assert gaps[1] < 0.09  # a stream that delivered again starts its back-off over
    assert 1 <= len(got) <= 6


def test_unopenable_stream_is_a_clear_error(micro_export, capsys):
    _, g1 = micro_export
    rc = main(["track", "rtsp://127.0.0.1:9/none", "--box", "1,2,3,4", "--model", str(g1), "--quiet"])
    assert rc == ExitCode.USAGE and "cannot open stream 'rtsp://127.0.0.1:9/none'" in capsys.readouterr().err


def test_file_source_keeps_every_frame(tmp_path):
    video = write_video(tmp_path / "in.avi", frames(20))
    src = FileSource(str(video))
    got = list(src)
    assert [f.index for f in got] == list(range(20)) and all(f.image is not None for f in got)
