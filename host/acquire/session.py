"""The device session: handshake, configuration, stream control and clock sync over a Link.

The session routes what the link delivers: HIGHRES_IMU to the sample sink (the logger), a read's
run of them at a time as a ``Samples`` block (no message objects unless asked for), everything
else to an inbox that the request/response calls below wait on. Each request is retried, since a
byte error can eat a command or its answer.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from protocol import RazorError, params as param_table, sparkfun
from protocol.codec import BOARD_COMPONENT
from protocol.recording import HIGHRES_IMU

RETRIES = 4
REPLY_TIMEOUT_S = 0.5
BOOT_WAIT_S = 1.5  # a board starting up says so in its first HEARTBEAT; the next comes 1 s later
STOCK_LOOK_S = 0.1  # how often the bytes heard are looked at for SparkFun's stock firmware


class HandshakeError(RazorError):
    """No board answered, or what answered is not a board speaking our protocol."""


class StockFirmwareError(HandshakeError):
    """The board is still on SparkFun's stock firmware (ASCII lines, not MAVLink)."""


def describe_heard(link) -> str:
    """What a port that gave no HEARTBEAT sent, in a few words."""
    heard = bytes(link.heard)
    stats = link.decoder.stats
    if not heard:
        return "nothing at all (is the board powered and running the project's firmware?)"
    printable = sum(32 <= b < 127 or b in (9, 10, 13) for b in heard) / len(heard)
    if stats.messages:
        return f"{stats.messages} MAVLink messages but no board HEARTBEAT"
    if printable > 0.9:
        text = heard[:60].decode("ascii", errors="replace").replace("\r", "\\r").replace("\n", "\\n")
        return (f"ASCII text, not MAVLink: {text!r} (a board running other firmware, such as the "
                f"SparkFun Razor AHRS sketch?)")
    return f"{link.counters.bytes_in} bytes, none of them a MAVLink frame (starts with {heard[:16].hex(' ')})"


IMU_SENSOR = "MPU-9250 accelerometer and gyro"
MAG_SENSOR = "AK8963 magnetometer"
SENSOR_BITS = {IMU_SENSOR: mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
               MAG_SENSOR: mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG}


@dataclass
class DeviceInfo:
    system: int
    component: int
    heartbeat: dict
    autopilot_version: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)
    missing: list = field(default_factory=list)  # sensors the board reports missing
    missing_text: str | None = None  # what the board said about them (STATUSTEXT)

    @property
    def uid(self) -> int:
        return int(self.autopilot_version.get("uid", 0))

    def as_dict(self) -> dict:
        out = {"system": self.system, "component": self.component, "uid": self.uid,
               "heartbeat": self.heartbeat, "autopilot_version": self.autopilot_version}
        if self.missing:
            out["missing_sensors"] = list(self.missing)
            out["missing_text"] = self.missing_text
        return out

    def firmware(self) -> str:
        """What AUTOPILOT_VERSION says of the firmware: its name (flight_custom_version) and version."""
        av = self.autopilot_version
        name = bytes(av.get("flight_custom_version", [])).rstrip(b"\0").decode("ascii", "replace") or "firmware"
        v = int(av.get("flight_sw_version", 0))
        return f"{name} {v >> 24}.{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF}"

    def missing_line(self) -> str:
        said = f" ({self.missing_text})" if self.missing_text else ""
        return f"the board reports its {' and '.join(self.missing)} missing{said}"


def _fields(msg) -> dict:
    d = msg.to_dict()
    d.pop("mavpackettype", None)
    return {k: (list(v) if isinstance(v, (list, tuple)) else
                v.hex() if isinstance(v, (bytes, bytearray)) else v) for k, v in d.items()}


class Samples:
    """Consecutive HIGHRES_IMU frames of one read from the port, in arrival order, all stamped
    with the read's host time: their device times and the link's counters as of each as arrays,
    their tlog records, and pymavlink messages only when asked for."""

    def __init__(self, frames, index: np.ndarray, host_usec: int, disconnects: int):
        self.frames = frames
        self.index = index
        self.host_usec = host_usec
        self.disconnects = disconnects  # the link's disconnections so far (none during a read)
        self.time_usec = frames.rows(index, HIGHRES_IMU)["time_usec"]
        self.seq_lost = frames.counters[index, frames.COUNTERS.index("seq_lost")]
        self.crc_errors = frames.counters[index, frames.COUNTERS.index("crc_errors")]

    def __len__(self) -> int:
        return self.index.size

    def message(self, j: int):
        return self.frames.message(int(self.index[j]))

    def messages(self) -> list:
        return [self.message(j) for j in range(len(self))]

    def records(self, which: np.ndarray) -> np.ndarray:
        """The samples ``which`` (a mask) as tlog records (uint8)."""
        return self.frames.records(self.index[which], self.host_usec)


class DeviceSession:
    def __init__(self, link, on_samples=None, on_other=None):
        self.link = link
        self.on_samples = on_samples or (lambda samples: None)
        self.on_other = on_other or (lambda msg, host_usec: None)
        self._inbox: deque = deque(maxlen=4096)
        self._cond = threading.Condition()
        self.target = (1, BOARD_COMPONENT)
        self.last_heartbeat = None
        link.on_frames = self._route

    def _route(self, frames, host_usec: int) -> None:
        """A read's frames, in order: runs of samples to on_samples, each other message to on_other
        and the inbox."""
        is_sample = frames.msgids == HIGHRES_IMU
        if is_sample.all():  # the usual read: samples only
            self.on_samples(Samples(frames, np.arange(len(frames)), host_usec, len(self.link.counters.gaps)))
            return
        edges = np.flatnonzero(np.diff(is_sample)) + 1
        for run in np.split(np.arange(len(frames)), edges):
            if is_sample[run[0]]:
                self.on_samples(Samples(frames, run, host_usec, len(self.link.counters.gaps)))
            else:
                for k in run:
                    self._other(frames.message(int(k)), host_usec)

    def _other(self, msg, host_usec: int) -> None:
        if msg.get_type() == "HEARTBEAT" and msg.type != mavlink.MAV_TYPE_GCS:
            self.last_heartbeat = (msg, host_usec)
        self.on_other(msg, host_usec)
        with self._cond:
            self._inbox.append((msg, host_usec))
            self._cond.notify_all()

    def wait_for(self, match, timeout: float):
        """The first message arriving from now on for which match(msg) is true, or None."""
        with self._cond:
            self._inbox.clear()
        return self._wait_more(match, timeout)

    def _request(self, send, match, what: str, timeout: float = REPLY_TIMEOUT_S):
        for _ in range(RETRIES):
            with self._cond:
                self._inbox.clear()
            send()
            reply = self._wait_more(match, timeout)
            if reply is not None:
                return reply
        raise HandshakeError(f"{self.link.url}: no answer to {what} after {RETRIES} tries")

    def _wait_more(self, match, timeout):
        """The first message in the inbox (or arriving within timeout) that matches, or None."""
        end = time.monotonic() + timeout
        with self._cond:
            while True:
                while self._inbox:
                    msg, _ = self._inbox.popleft()
                    if match(msg):
                        return msg
                left = end - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    # --- handshake ------------------------------------------------------------------------

    def wait_heartbeat(self, timeout: float = 3.0):
        """The board's next HEARTBEAT; one saying it is still starting (MAV_STATE_BOOT: probing
        its sensors) is followed by the next, a second later. A board on SparkFun's stock firmware
        is told apart by its lines of text within a fraction of a second (StockFirmwareError), and
        nothing is ever sent to it."""
        def board(m):
            return m.get_type() == "HEARTBEAT" and m.type not in (mavlink.MAV_TYPE_GCS,)
        with self._cond:
            self._inbox.clear()
        end = time.monotonic() + timeout
        hb = None
        while hb is None and time.monotonic() < end:
            hb = self._wait_more(board, min(STOCK_LOOK_S, end - time.monotonic()))
            stock = [] if hb is not None else sparkfun.heard_layouts(bytes(self.link.heard))
            if stock:
                raise StockFirmwareError(
                    f"{self.link.url}: this board runs SparkFun's stock firmware (lines of text: "
                    f"{sparkfun.describe(stock)}), and nothing was sent to it (each character "
                    "would change one of its saved settings); flash the project's firmware "
                    "(docs/firmware.md), or save its output and convert it with razor-import sparkfun")
        if hb is not None and hb.system_status == mavlink.MAV_STATE_BOOT:
            hb = self._wait_more(board, BOOT_WAIT_S) or hb
        if hb is None:
            raise HandshakeError(f"{self.link.url}: no HEARTBEAT within {timeout:g} s; heard "
                                 f"{describe_heard(self.link)}")
        self.target = (hb.get_srcSystem(), hb.get_srcComponent())
        return hb

    def handshake(self, timeout: float = 3.0) -> DeviceInfo:
        """HEARTBEAT, AUTOPILOT_VERSION and every parameter. A board without its accelerometer
        and gyro is a HandshakeError that names what it lacks; one without its magnetometer is
        described in ``DeviceInfo.missing``."""
        hb = self.wait_heartbeat(timeout)
        info = DeviceInfo(self.target[0], self.target[1], _fields(hb))
        if hb.system_status == mavlink.MAV_STATE_CRITICAL:
            info.missing, info.missing_text = self.missing_sensors()
            if IMU_SENSOR in info.missing:
                raise HandshakeError(f"{self.link.url}: {info.missing_line()}: nothing to record")
        av = self._request(
            lambda: self.command(mavlink.MAV_CMD_REQUEST_MESSAGE,
                                 mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, wait=False),
            lambda m: m.get_type() == "AUTOPILOT_VERSION", "REQUEST_MESSAGE(AUTOPILOT_VERSION)")
        info.autopilot_version = _fields(av)
        info.params = self.fetch_params()
        return info

    def heartbeat_now(self, timeout: float):
        """The board's HEARTBEAT now: asked for (REQUEST_MESSAGE), else the next it sends of its
        own (once a second); None when none comes within timeout."""
        with self._cond:
            self._inbox.clear()
        self.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HEARTBEAT, wait=False)
        return self._wait_more(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == self.target[0],
                               timeout)

    def sys_status(self, match=lambda m: m.get_type() == "SYS_STATUS"):
        """The board's SYS_STATUS now (REQUEST_MESSAGE)."""
        return self._request(lambda: self.command(mavlink.MAV_CMD_REQUEST_MESSAGE,
                                                  mavlink.MAVLINK_MSG_ID_SYS_STATUS, wait=False),
                             match, "REQUEST_MESSAGE(SYS_STATUS)")

    def missing_sensors(self) -> tuple[list[str], str | None]:
        """The sensors whose health SYS_STATUS does not report, and the board's own words on them
        (the STATUSTEXT it sends right after)."""
        critical = []

        def status(m):
            if m.get_type() == "STATUSTEXT" and m.severity <= mavlink.MAV_SEVERITY_CRITICAL:
                critical.append(m.text)
            return m.get_type() == "SYS_STATUS"

        reply = self.sys_status(status)
        text = self._wait_more(lambda m: m.get_type() == "STATUSTEXT"
                               and m.severity <= mavlink.MAV_SEVERITY_CRITICAL, REPLY_TIMEOUT_S)
        if text is not None:
            critical.append(text.text)
        health = reply.onboard_control_sensors_health
        missing = [name for name, bits in SENSOR_BITS.items() if health & bits != bits]
        if IMU_SENSOR in missing:
            missing = [IMU_SENSOR]  # the magnetometer is reached through it: not known either way
        return missing, (critical[-1] if critical else None)

    def settings(self) -> dict | None:
        """Where the board says its parameter values came from (a REQUEST_MESSAGE of STATUSTEXT,
        answered by a STATUSTEXT in protocol.params' words): ``{"from": "flash" | "defaults",
        "why": ..., "set_by_host": bool, "text": the board's words}`` (protocol.params.settings_said),
        or None from a board that does not say (a firmware from before it kept its settings in
        flash refuses the request)."""
        said = {}

        def answer(m):
            if m.get_type() == "COMMAND_ACK" and m.command == mavlink.MAV_CMD_REQUEST_MESSAGE:
                return m.result != mavlink.MAV_RESULT_ACCEPTED  # refused: it will not say
            if m.get_type() == "STATUSTEXT":
                said.update(param_table.settings_said(m.text) or {})
                return bool(said)
            return False

        self._request(lambda: self.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_STATUSTEXT,
                                           wait=False),
                      answer, "REQUEST_MESSAGE(STATUSTEXT)")
        return said or None

    def fetch_params(self) -> dict:
        values: dict = {}
        count = None
        for _ in range(RETRIES):
            with self._cond:
                self._inbox.clear()
            if count is None:
                self.link.send(mavlink.MAVLink_param_request_list_message(*self.target))
            else:
                for index in sorted(set(range(count)) - set(values)):
                    self.link.send(mavlink.MAVLink_param_request_read_message(*self.target, b"", index))
            end = time.monotonic() + REPLY_TIMEOUT_S * 2
            while time.monotonic() < end and (count is None or len(values) < count):
                msg = self._wait_more(lambda m: m.get_type() == "PARAM_VALUE", end - time.monotonic())
                if msg is not None:
                    count = msg.param_count
                    values[msg.param_index] = (param_table.decode_param_id(msg.param_id),
                                               float(msg.param_value))
            if count is not None and len(values) >= count:
                return dict(values[i] for i in sorted(values))
        raise HandshakeError(f"{self.link.url}: parameter list incomplete "
                             f"({len(values)} of {count if count is not None else '?'})")

    # --- configuration --------------------------------------------------------------------

    def command(self, command: int, *params: float, wait: bool = True) -> int | None:
        """COMMAND_LONG; with wait, returns the COMMAND_ACK result (retrying until one comes)."""
        p = list(params) + [0.0] * (7 - len(params))
        send = lambda: self.link.send(mavlink.MAVLink_command_long_message(*self.target, command, 0, *p))
        if not wait:
            send()
            return None
        ack = self._request(send, lambda m: m.get_type() == "COMMAND_ACK" and m.command == command,
                            f"command {command}")
        return ack.result

    def set_param(self, name: str, value: float) -> float:
        """PARAM_SET, confirmed by the PARAM_VALUE echo; HandshakeError if the board refuses."""
        param = param_table.get(name)
        value = param.validate(value)
        echo = self._request(
            lambda: self.link.send(mavlink.MAVLink_param_set_message(
                *self.target, name.encode(), value, param.type)),
            lambda m: m.get_type() == "PARAM_VALUE" and param_table.decode_param_id(m.param_id) == name,
            f"PARAM_SET {name}")
        if echo.param_value != value:
            raise HandshakeError(f"{self.link.url}: the board kept {name} = {echo.param_value:g} "
                                 f"instead of {value:g}")
        return echo.param_value

    def set_stream(self, interval_usec: int) -> None:
        """HIGHRES_IMU interval: 0 every sample, -1 off."""
        result = self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, HIGHRES_IMU, interval_usec)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise HandshakeError(f"{self.link.url}: SET_MESSAGE_INTERVAL refused (result {result})")

    def restream(self, params) -> bool:
        """After a reconnect (the board may have restarted): set params ((name, value) pairs) and
        start the stream again; False when the board did not answer (try again later)."""
        try:
            for name, value in params:
                self.set_param(name, value)
            self.set_stream(0)
            return True
        except HandshakeError:
            return False

    def timesync(self) -> dict:
        """One TIMESYNC exchange: device clock minus host clock (s) and the round trip (s)."""
        t0 = time.time_ns()
        reply = self._request(lambda: self.link.send(mavlink.MAVLink_timesync_message(0, t0)),
                              lambda m: m.get_type() == "TIMESYNC" and m.ts1 == t0 and m.tc1 != 0,
                              "TIMESYNC")
        t1 = time.time_ns()
        return {"offset_s": (reply.tc1 - (t0 + t1) / 2) * 1e-9, "rtt_s": (t1 - t0) * 1e-9}
