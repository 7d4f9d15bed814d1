"""Ground-station mode: MAVLink 2 camera tracking. Commands and status fields are checked against
pymavlink's own `common` dialect; a second pymavlink endpoint on 127.0.0.1 plays the ground station."""

import math
import queue
import socket
import threading
import time

import numpy as np
import pytest

pytest.importorskip("pymavlink")

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as m  # noqa: E402

from matrack_rt import Tracker  # noqa: E402
from matrack_rt.cli import main  # noqa: E402
from matrack_rt.mavlink import CameraTrackingLink, parse_command, status_fields  # noqa: E402
from matrack_rt.track_loop import ExitCode, run_track  # noqa: E402
from matrack_rt.video import Frame  # noqa: E402

W, H = 320, 240


class FakeCommand:
    def __init__(self, command, *params, src=(255, 190)):
        self.command = command
        for i, v in enumerate((list(params) + [0.0] * 7)[:7], 1):
            setattr(self, f"param{i}", v)
        self._src = src

    def get_srcSystem(self):  # noqa: N802 - pymavlink's spelling
        return self._src[0]

    def get_srcComponent(self):  # noqa: N802
        return self._src[1]


@pytest.mark.parametrize("params, action, box", [
    ((m.MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.25, 0.5, 0.5, 0.75), "start", (80, 120, 80, 60)),
    ((m.MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.5, 0.5, 0.25, 0.75), "deny", None),    # corners swapped
    ((m.MAV_CMD_CAMERA_TRACK_RECTANGLE, -0.1, 0.5, 0.2, 0.75), "deny", None),    # left of the image
    ((m.MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.2, 0.5, 1.2, 0.75), "deny", None),     # right of it
    ((m.MAV_CMD_CAMERA_TRACK_RECTANGLE, float("nan"), 0.5, 0.6, 0.75), "deny", None),
    ((m.MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.1, 0.1, 0.2, 0.2, 42), "ignore", None),  # another camera
    ((m.MAV_CMD_CAMERA_TRACK_POINT, 0.5, 0.5, 0.0), "start", (160 - 24, 120 - 24, 48, 48)),  # default size
    ((m.MAV_CMD_CAMERA_TRACK_POINT, 0.5, 0.5, 0.05), "start", (160 - 16, 120 - 16, 32, 32)),  # r * W
    ((m.MAV_CMD_CAMERA_TRACK_POINT, 1.5, 0.5, 0.0), "deny", None),
    ((m.MAV_CMD_CAMERA_STOP_TRACKING,), "stop", None),
    ((m.MAV_CMD_DO_SET_MODE, 1, 2, 3), "ignore", None),
])
def test_parse_command(params, action, box):
    cmd = parse_command(FakeCommand(*params), (W, H), point_size=48, camera_id=m.MAV_COMP_ID_CAMERA)
    assert cmd.action == action
    if box is not None:
        np.testing.assert_allclose(cmd.box, box)
    if action == "deny":
        assert "outside the image" in cmd.reason and len(cmd.reason) <= 50  # fits one STATUSTEXT


def test_command_ids_are_the_dialects():
    # ids above 255: MAVLink 2 only
    assert m.MAVLINK_MSG_ID_CAMERA_TRACKING_IMAGE_STATUS == 275
    assert (m.MAV_CMD_CAMERA_TRACK_POINT, m.MAV_CMD_CAMERA_TRACK_RECTANGLE, m.MAV_CMD_CAMERA_STOP_TRACKING) == \
        (2004, 2005, 2010)


@pytest.mark.parametrize("state, box, mode, expected", [
    ("active", (80, 120, 80, 60), m.CAMERA_TRACKING_MODE_RECTANGLE,
     {"tracking_status": m.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE, "rec_top_x": 0.25, "rec_top_y": 0.5,
      "rec_bottom_x": 0.5, "rec_bottom_y": 0.75, "target_data": m.CAMERA_TRACKING_TARGET_DATA_IN_STATUS}),
    ("idle", None, m.CAMERA_TRACKING_MODE_RECTANGLE,
     {"tracking_status": m.CAMERA_TRACKING_STATUS_FLAGS_IDLE, "tracking_mode": m.CAMERA_TRACKING_MODE_NONE,
      "target_data": 0}),
    ("error", (0, 0, 32, 24), m.CAMERA_TRACKING_MODE_POINT,
     {"tracking_status": m.CAMERA_TRACKING_STATUS_FLAGS_ERROR, "point_x": 0.05, "point_y": 0.05, "radius": 0.05}),
])
def test_status_fields(state, box, mode, expected):
    f = status_fields(state, box, mode, (W, H))
    for k, v in expected.items():
        assert f[k] == pytest.approx(v), k
    if box is None:
        assert math.isnan(f["rec_top_x"])


def free_udp_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class QueueSource:
    """Frames handed over one at a time by the test (the ground station sets the pace)."""

    live, dropped, fps = True, 0, 30.0

    def __init__(self):
        self.q = queue.Queue()

    def __len__(self):
        return 0

    def __iter__(self):
        i = 0
        while (img := self.q.get()) is not None:
            yield Frame(i, img)
            i += 1


def scene(i):
    f = np.random.default_rng(i).integers(0, 50, (H, W, 3), dtype=np.uint8)
    f[100:140, 100 + 2 * i:140 + 2 * i] = (220, 200, 80)
    return f


class GroundStation:
    """The other end: a pymavlink endpoint on 127.0.0.1 that keeps every message it receives."""

    def __init__(self, port):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190,
                                               dialect="common")
        self.received = []

    def wait(self, kind, timeout=5.0, **match):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = self.conn.recv_match(blocking=True, timeout=0.2)
            if msg is None:
                continue
            self.received.append(msg)
            if msg.get_type() == kind and all(getattr(msg, k) == v for k, v in match.items()):
                return msg
        raise AssertionError(f"no {kind} {match} within {timeout} s")

    def of(self, kind):
        return [msg for msg in self.received if msg.get_type() == kind]

    def command(self, cmd, *params):
        p = (list(params) + [0.0] * 7)[:7]
        self.conn.mav.command_long_send(1, m.MAV_COMP_ID_CAMERA, cmd, 0, *p)


def test_ground_station_session(tmp_path, micro_export):
    _, g1 = micro_export
    port = free_udp_port()
    gcs = GroundStation(port)
    link = CameraTrackingLink(f"udpout:127.0.0.1:{port}")
    src = QueueSource()
    out = tmp_path / "boxes.txt"
    result = {}
    runner = threading.Thread(target=lambda: result.update(s=run_track(
        Tracker(str(g1), lost_threshold=0.0), src, None, out, progress=False, link=link)))
    runner.start()
    frame_no = 0

    def frame():
        """Hand over the next frame; every frame answers exactly one status message."""
        nonlocal frame_no
        src.q.put(scene(frame_no))
        frame_no += 1
        return gcs.wait("CAMERA_TRACKING_IMAGE_STATUS")

    def until_ack(cmd):
        """Frames until the command's ACK is in (a command is read when the next frame comes)."""
        for _ in range(20):
            frame()
            acks = [a for a in gcs.of("COMMAND_ACK") if a.command == cmd]
            if acks:
                return acks[-1]
            time.sleep(0.05)
        raise AssertionError("no COMMAND_ACK")

    try:
        assert frame().tracking_status == m.CAMERA_TRACKING_STATUS_FLAGS_IDLE
        hb = gcs.of("HEARTBEAT")[0]
        assert hb.type == m.MAV_TYPE_CAMERA and hb.get_srcComponent() == m.MAV_COMP_ID_CAMERA
        # a rectangle outside the image is denied, with the reason as STATUSTEXT
        gcs.command(m.MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.5, 0.5, 1.4, 0.9)
        assert until_ack(m.MAV_CMD_CAMERA_TRACK_RECTANGLE).result == m.MAV_RESULT_DENIED
        assert "outside the image" in gcs.of("STATUSTEXT")[-1].text
        # start on a rectangle: accepted, then one active status per frame
        gcs.command(m.MAV_CMD_CAMERA_TRACK_RECTANGLE, 100 / W, 100 / H, 140 / W, 140 / H)
        gcs.received.clear()
        ack = until_ack(m.MAV_CMD_CAMERA_TRACK_RECTANGLE)
        assert ack.result == m.MAV_RESULT_ACCEPTED and ack.target_system == 255
        start = frame_no - 1  # the frame that took the command
        for _ in range(10):
            frame()
        gcs.command(m.MAV_CMD_CAMERA_STOP_TRACKING)
        until_ack(m.MAV_CMD_CAMERA_STOP_TRACKING)
        stopped = frame_no - 1
    finally:
        src.q.put(None)
        runner.join(10)
        link.close()
    statuses = gcs.of("CAMERA_TRACKING_IMAGE_STATUS")  # since the accepted command
    rows = np.loadtxt(out, delimiter=",")
    assert rows.shape == (frame_no, 4)
    assert (rows[:start] == 0).all() and (rows[stopped:] == 0).all()  # not tracking: 0,0,0,0
    np.testing.assert_allclose(rows[start], (100, 100, 40, 40), atol=0.01)  # init on the commanded rectangle
    first = frame_no - len(statuses)
    for i, st in enumerate(statuses, first):
        if start <= i < stopped:
            x, y, w, h = rows[i]
            assert st.tracking_status == m.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE
            assert st.tracking_mode == m.CAMERA_TRACKING_MODE_RECTANGLE
            np.testing.assert_allclose([st.rec_top_x, st.rec_top_y, st.rec_bottom_x, st.rec_bottom_y],
                                       [x / W, y / H, (x + w) / W, (y + h) / H], atol=1e-4)
        else:
            assert st.tracking_status == m.CAMERA_TRACKING_STATUS_FLAGS_IDLE and math.isnan(st.rec_top_x)
    assert stopped - start >= 11
    assert result["s"].exit_code == ExitCode.OK and result["s"].inits == 1


def test_silent_ground_station_is_reported_with_exit_6(tmp_path, micro_export, capsys):
    _, g1 = micro_export
    port = free_udp_port()
    gcs = GroundStation(port)
    link = CameraTrackingLink(f"udpout:127.0.0.1:{port}", silence_timeout_s=0.3)
    src = QueueSource()
    out = tmp_path / "boxes.txt"
    result = {}
    runner = threading.Thread(target=lambda: result.update(s=run_track(
        Tracker(str(g1)), src, (100, 100, 40, 40), out, progress=False, link=link)))
    runner.start()
    try:
        src.q.put(scene(0))
        gcs.wait("HEARTBEAT")
        gcs.conn.mav.heartbeat_send(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE)
        time.sleep(0.1)
        src.q.put(scene(1))
        gcs.conn.close()  # the ground station goes away
        for i in range(2, 8):
            time.sleep(0.1)
            src.q.put(scene(i))
    finally:
        src.q.put(None)
        runner.join(10)
        link.close()
    s = result["s"]
    assert s.exit_code == ExitCode.LINK_ERROR and s.tracked == 7
    assert "went silent" in capsys.readouterr().err
    assert len(out.read_text().splitlines()) == 8  # tracking went on, every row on disk


def test_box_is_required_without_mavlink(tmp_path, micro_export, capsys):
    _, g1 = micro_export
    assert main(["track", str(tmp_path), "--model", str(g1), "--quiet"]) == ExitCode.USAGE
    assert "--box x,y,w,h is required" in capsys.readouterr().err


def test_cli_mavlink_without_box_waits_idle(tmp_path, micro_export):
    import cv2

    _, g1 = micro_export
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(5):
        cv2.imwrite(str(folder / f"{i:04d}.png"), scene(i))
    port = free_udp_port()
    gcs = GroundStation(port)
    rc = main(["track", str(folder), "--model", str(g1), "--mavlink", f"udpout:127.0.0.1:{port}",
               "--out", str(tmp_path / "b.txt"), "--quiet"])
    assert rc == ExitCode.OK
    assert gcs.wait("CAMERA_TRACKING_IMAGE_STATUS").tracking_status == m.CAMERA_TRACKING_STATUS_FLAGS_IDLE
    assert (np.loadtxt(tmp_path / "b.txt", delimiter=",") == 0).all()
