"""Ground-station mode: the tracker as a MAVLink camera component (``pymavlink``, optional extra).

The camera protocol's tracking messages (MAVLink 2 only: their ids are above 255):

- out: ``HEARTBEAT`` once a second (``MAV_TYPE_CAMERA``), ``CAMERA_TRACKING_IMAGE_STATUS`` for every
  frame (rectangle in normalized image coordinates; status active / idle / error), ``COMMAND_ACK``
  for every command addressed to us, and a ``STATUSTEXT`` with the reason when one is denied;
- in: ``MAV_CMD_CAMERA_TRACK_RECTANGLE`` (start or re-init on a rectangle),
  ``MAV_CMD_CAMERA_TRACK_POINT`` (start on a box around a point) and
  ``MAV_CMD_CAMERA_STOP_TRACKING``, as ``COMMAND_LONG`` or ``COMMAND_INT``.

Command parsing and status building are pure functions (:func:`parse_command`,
:func:`status_fields`), tested without a socket; :class:`CameraTrackingLink` moves them over a
pymavlink connection and notices when the ground station goes silent.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass

from .errors import MATrackError

os.environ.setdefault("MAVLINK20", "1")  # the tracking messages exist only in MAVLink 2


class MavlinkError(MATrackError, OSError):
    """pymavlink missing, or a connection string it cannot open."""


def _dialect():
    try:
        from pymavlink.dialects.v20 import common
    except ImportError as exc:  # pragma: no cover - exercised where pymavlink is absent
        raise MavlinkError("--mavlink needs pymavlink: pip install 'matrack-rt[mavlink]'") from exc
    return common


@dataclass(frozen=True)
class Command:
    """What the ground station asked for, in frame pixels.

    ``action`` is "start" (``box`` set), "stop", "deny" (``reason`` set) or "ignore" (not for us).
    """

    action: str
    command: int
    box: tuple[float, float, float, float] | None = None
    mode: int = 0
    reason: str = ""
    sender: tuple[int, int] = (0, 0)


def _finite(*values: float) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def parse_command(msg, frame_size: tuple[int, int], point_size: float, camera_id: int) -> Command:
    """Turn a COMMAND_LONG / COMMAND_INT into a :class:`Command` for a ``(width, height)`` frame.

    TRACK_POINT with radius r > 0 starts on a square of side 2 r W (the radius is normalized to the
    image width); with r <= 0 on a square of ``point_size`` px. Rectangles and points must lie in
    the image (normalized 0..1, top-left before bottom-right) or the command is denied.
    """
    m = _dialect()
    w, h = frame_size
    cmd = int(msg.command)
    sender = (int(msg.get_srcSystem()), int(msg.get_srcComponent()))
    p = [float(getattr(msg, f"param{i}")) for i in range(1, 5)]
    if cmd == m.MAV_CMD_CAMERA_TRACK_RECTANGLE:
        # param5 of COMMAND_LONG; COMMAND_INT carries it in its integer field x
        target_camera = float(getattr(msg, "param5", getattr(msg, "x", 0)) or 0)
    elif cmd == m.MAV_CMD_CAMERA_TRACK_POINT:
        target_camera = p[3]
    elif cmd == m.MAV_CMD_CAMERA_STOP_TRACKING:
        target_camera = p[0]
    else:
        return Command("ignore", cmd, sender=sender)
    if _finite(target_camera) and int(target_camera) not in (0, camera_id):
        return Command("ignore", cmd, sender=sender)
    if cmd == m.MAV_CMD_CAMERA_STOP_TRACKING:
        return Command("stop", cmd, sender=sender)
    if cmd == m.MAV_CMD_CAMERA_TRACK_RECTANGLE:
        x0, y0, x1, y1 = p
        if not _finite(x0, y0, x1, y1) or not (0 <= x0 < x1 <= 1 and 0 <= y0 < y1 <= 1):
            # STATUSTEXT carries 50 characters: the verdict first, then the corners
            return Command("deny", cmd, reason=f"rect outside the image: ({x0:.2f},{y0:.2f})-({x1:.2f},{y1:.2f})",
                           sender=sender)
        box = (x0 * w, y0 * h, (x1 - x0) * w, (y1 - y0) * h)
        mode = m.CAMERA_TRACKING_MODE_RECTANGLE
    else:
        x, y, r = p[0], p[1], p[2]
        if not _finite(x, y) or not (0 <= x <= 1 and 0 <= y <= 1):
            return Command("deny", cmd, reason=f"point outside the image: ({x:.2f},{y:.2f})", sender=sender)
        side = 2 * r * w if _finite(r) and r > 0 else point_size
        box = (x * w - side / 2, y * h - side / 2, side, side)
        mode = m.CAMERA_TRACKING_MODE_POINT
    if box[2] < 1 or box[3] < 1:
        return Command("deny", cmd, reason=f"target of {box[2]:.1f}x{box[3]:.1f} px is smaller than 1 px", sender=sender)
    return Command("start", cmd, box=box, mode=mode, sender=sender)


def status_fields(state: str, box, mode: int, frame_size: tuple[int, int]) -> dict:
    """CAMERA_TRACKING_IMAGE_STATUS fields. ``state``: "active", "idle" (not tracking, or the target
    is lost: the last rectangle is kept) or "error" (a frame that did not decode while tracking)."""
    m = _dialect()
    w, h = frame_size
    flags = {"active": m.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE, "idle": m.CAMERA_TRACKING_STATUS_FLAGS_IDLE,
             "error": m.CAMERA_TRACKING_STATUS_FLAGS_ERROR}[state]
    nan = float("nan")
    fields = dict(tracking_status=flags, tracking_mode=mode if box is not None else m.CAMERA_TRACKING_MODE_NONE,
                  target_data=0, point_x=nan, point_y=nan, radius=nan, rec_top_x=nan, rec_top_y=nan,
                  rec_bottom_x=nan, rec_bottom_y=nan)
    if box is not None:
        x, y, bw, bh = (float(v) for v in box)
        fields.update(target_data=m.CAMERA_TRACKING_TARGET_DATA_IN_STATUS,
                      rec_top_x=x / w, rec_top_y=y / h, rec_bottom_x=(x + bw) / w, rec_bottom_y=(y + bh) / h)
        if mode == m.CAMERA_TRACKING_MODE_POINT:
            fields.update(point_x=(x + bw / 2) / w, point_y=(y + bh / 2) / h, radius=max(bw, bh) / 2 / w)
    return fields


class CameraTrackingLink:
    """A pymavlink connection speaking the camera tracking protocol for one tracker."""

    def __init__(self, url: str, system_id: int = 1, component_id: int | None = None,
                 point_size: float = 48.0, silence_timeout_s: float = 5.0) -> None:
        m = _dialect()
        from pymavlink import mavutil

        self.m = m
        self.component_id = component_id if component_id is not None else m.MAV_COMP_ID_CAMERA
        try:
            self.conn = mavutil.mavlink_connection(url, source_system=system_id,
                                                   source_component=self.component_id, dialect="common")
        except Exception as exc:  # pymavlink raises several types for bad strings / ports
            raise MavlinkError(f"cannot open MAVLink connection {url!r}: {exc}") from exc
        self.url = url
        self.point_size = point_size
        self.silence_timeout_s = silence_timeout_s
        self._last_heartbeat = 0.0
        self._last_heard: float | None = None
        self.link_lost = False
        self.send_errors = 0
        self.messages_sent = 0

    def _send(self, fn, *args, **kwargs) -> None:
        try:
            fn(*args, **kwargs)
            self.messages_sent += 1
        except OSError:
            self.send_errors += 1  # the endpoint went away; keep tracking, report it at the end

    def heartbeat(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        if now - self._last_heartbeat >= 1.0:
            m = self.m
            self._send(self.conn.mav.heartbeat_send, m.MAV_TYPE_CAMERA, m.MAV_AUTOPILOT_INVALID, 0, 0,
                       m.MAV_STATE_ACTIVE)
            self._last_heartbeat = now

    def poll(self, frame_size: tuple[int, int]) -> list[Command]:
        """Commands received since the last call (acknowledged here), oldest first."""
        m, out = self.m, []
        while True:
            try:
                msg = self.conn.recv_match(blocking=False)
            except OSError:
                msg = None
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA":
                continue
            self._last_heard = time.monotonic()
            self.link_lost = False
            if msg.get_type() not in ("COMMAND_LONG", "COMMAND_INT"):
                continue
            if getattr(msg, "target_system", 0) not in (0, self.conn.source_system) or \
                    getattr(msg, "target_component", 0) not in (0, self.component_id):
                continue
            cmd = parse_command(msg, frame_size, self.point_size, self.component_id)
            if cmd.action == "ignore":
                continue
            result = m.MAV_RESULT_DENIED if cmd.action == "deny" else m.MAV_RESULT_ACCEPTED
            self._send(self.conn.mav.command_ack_send, cmd.command, result, 0, 0, cmd.sender[0], cmd.sender[1])
            if cmd.reason:  # COMMAND_ACK has no text: the reason follows as STATUSTEXT (50 chars max)
                self._send(self.conn.mav.statustext_send, m.MAV_SEVERITY_WARNING, cmd.reason[:50].encode())
            out.append(cmd)
        if self._last_heard is not None and time.monotonic() - self._last_heard > self.silence_timeout_s \
                and not self.link_lost:
            self.link_lost = True
        return out

    def status(self, state: str, box, mode: int, frame_size: tuple[int, int]) -> None:
        f = status_fields(state, box, mode, frame_size)
        self._send(self.conn.mav.camera_tracking_image_status_send, f["tracking_status"], f["tracking_mode"],
                   f["target_data"], f["point_x"], f["point_y"], f["radius"], f["rec_top_x"], f["rec_top_y"],
                   f["rec_bottom_x"], f["rec_bottom_y"], 0)

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass
