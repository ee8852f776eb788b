"""The project's Razor M0 firmware as a state machine: messages in, frames out, no ports or clocks.

What the firmware does (DESIGN.md, wire protocol):
- HEARTBEAT at 1 Hz of device time, its ``custom_mode`` carrying the number of samples emitted
  since boot (mod 2^32), so a host can count exactly what it did not receive;
- HIGHRES_IMU for every sample at the message interval, with the 64-bit device time (or, in naive
  mode, the 32-bit ``micros()`` that wraps every 71.6 minutes). The stream is off at boot (a host
  starts it with SET_MESSAGE_INTERVAL, interval 0 = every sample), so nothing piles up unread
  before a host is there, unless ``stream_on_boot``;
- the parameter protocol over ``protocol.params`` (list, read, set; a set takes effect at once:
  rate, full scales, filter, magnetometer rate, buffer size), values C-cast encoded;
- COMMAND_LONG / COMMAND_INT: SET_MESSAGE_INTERVAL, GET_MESSAGE_INTERVAL, REQUEST_MESSAGE,
  REQUEST_AUTOPILOT_CAPABILITIES, PREFLIGHT_REBOOT_SHUTDOWN, each answered by COMMAND_ACK; any other
  command gets MAV_RESULT_UNSUPPORTED, never silence;
- AUTOPILOT_VERSION with a stable board uid (the SAMD21's 128-bit serial number); TIMESYNC replies;
- a bounded transmit buffer of samples (``IMU_TX_BUF``): when the link cannot take them, the oldest
  samples are dropped, counted, and reported by STATUSTEXT (at most once a second). Sequence numbers
  are given when a frame is sent, so dropped samples leave a gap in ``time_usec`` but not in ``seq``.
- Anything else a ground station sends (its HEARTBEAT, REQUEST_DATA_STREAM, unknown messages,
  garbage) is tolerated and counted.
"""

from __future__ import annotations

import hashlib
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from firmware_emu.sensor_model import SensorConfig
from protocol import codec, params as param_table
from protocol.codec import BOARD_COMPONENT, BOARD_SYSTEM, Encoder, StreamDecoder
from protocol.errors import ParamError
from protocol.recording import HIGHRES_IMU, Recording

FIRMWARE_VERSION = (0, 1, 0)
USB_VENDOR_ID = 0x1B4F
USB_PRODUCT_ID = 0x9D0F
DEFAULT_SERIAL = hashlib.sha256(b"razor-emu board").digest()[:16]
CONTROL_QUEUE_MAX = 512
IMU_DTYPE = codec.wire_dtype(HIGHRES_IMU)
IMU_FRAME_BYTES = 12 + IMU_DTYPE.itemsize
SENSOR_PARAMS = {"IMU_ODR_HZ", "IMU_GYRO_FSR", "IMU_ACCEL_FSR", "IMU_DLPF_HZ", "MAG_ODR_HZ", "MAG_BITS"}


def imu_rows(block: Recording) -> np.ndarray:
    """HIGHRES_IMU wire rows for a block of samples (magnetometer in gauss)."""
    rows = np.zeros(len(block), IMU_DTYPE)
    rows["time_usec"] = block.time_usec
    for i, axis in enumerate("xyz"):
        rows[axis + "acc"] = block.accel[:, i]
        rows[axis + "gyro"] = block.gyro[:, i]
        rows[axis + "mag"] = block.mag[:, i]
    rows["temperature"] = block.temperature
    rows["fields_updated"] = block.fields_updated
    return rows


class SampleQueue:
    """The transmit buffer: HIGHRES_IMU rows, oldest first, bounded by the caller."""

    def __init__(self) -> None:
        self._blocks: deque[np.ndarray] = deque()
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def push(self, rows: np.ndarray) -> None:
        if rows.size:
            self._blocks.append(rows)
            self._n += rows.size

    def pop(self, k: int) -> np.ndarray:
        """Remove and return up to k oldest rows."""
        out = []
        while k > 0 and self._blocks:
            block = self._blocks[0]
            if block.size <= k:
                out.append(self._blocks.popleft())
                k -= block.size
            else:
                out.append(block[:k])
                self._blocks[0] = block[k:]
                k = 0
        taken = np.concatenate(out) if out else np.zeros(0, IMU_DTYPE)
        self._n -= taken.size
        return taken

    def clear(self) -> int:
        n = self._n
        self._blocks.clear()
        self._n = 0
        return n


@dataclass
class Outgoing:
    """Frames ready for the wire: bytes, the end offset of each frame, which are HIGHRES_IMU."""

    data: bytes
    frame_ends: np.ndarray
    is_imu: np.ndarray


@dataclass
class FirmwareStats:
    samples_emitted: int = 0
    dropped_overflow: int = 0
    dropped_disconnected: int = 0
    dropped_reboot: int = 0
    heartbeats: int = 0
    reboots: int = 0
    control_dropped: int = 0
    received: dict = field(default_factory=dict)  # message type -> count
    commands: dict = field(default_factory=dict)  # command id -> count
    param_rejects: int = 0


class Firmware:
    def __init__(self, source, *, params: dict | None = None, serial: bytes = DEFAULT_SERIAL,
                 naive_clock: bool = False, uptime_usec: int = 0, stream_on_boot: bool = False):
        self.source = source
        self.params = param_table.defaults()
        # what the source dictates (a replayed recording's own rate may be none the table allows)
        self.params.update(source.default_params)
        if params:
            self.params.update(param_table.validate(params))
        self.config = SensorConfig.from_params(self.params)
        self.serial = bytes(serial)
        self.naive_clock = naive_clock
        self.stream_on_boot = stream_on_boot
        self.stats = FirmwareStats()
        self.connected = True
        self.samples = SampleQueue()
        self._power_on(uptime_usec)

    # --- state ----------------------------------------------------------------------------

    def reboot(self) -> None:
        """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: back to the power-on state; what was buffered is lost."""
        self.stats.dropped_reboot += self.samples.clear()
        self.stats.reboots += 1
        self._power_on()

    def _power_on(self, uptime_usec: int = 0) -> None:
        """Device clock at uptime_usec (0 after a reboot; a board found running has been up for
        a while), buffers empty, default stream; parameters persist (the firmware keeps them in
        flash)."""
        self.now_usec = self.source.restart(uptime_usec)
        self.encoder = Encoder(BOARD_SYSTEM, BOARD_COMPONENT)
        self.decoder = StreamDecoder()
        self.control: deque = deque()
        self.samples = SampleQueue()
        self.interval_usec: int | None = None if self.stream_on_boot else -1  # None: every sample; -1: off
        self._phase = 0
        self._next_heartbeat = self.now_usec
        self._unreported_drops = 0
        self._last_report_usec = -10**12
        self.reboot_pending = False
        self.emitted_since_boot = 0
        if self.interval_usec != -1:
            self.source.resume(self.now_usec)

    @property
    def capacity(self) -> int:
        return int(self.params["IMU_TX_BUF"])

    @property
    def pending_samples(self) -> int:
        return len(self.samples)

    def _queue(self, msg) -> None:
        if len(self.control) >= CONTROL_QUEUE_MAX:
            self.stats.control_dropped += 1
            return
        self.control.append(msg)

    # --- time -----------------------------------------------------------------------------

    def next_sample_usec(self) -> int | None:
        return self.source.next_time_usec(self.config)

    def advance(self, t_usec: int) -> None:
        """Run the firmware up to device time t_usec: sample, buffer, heartbeat, report drops."""
        if t_usec < self.now_usec:
            return
        while self._next_heartbeat <= t_usec:
            self._queue(self._heartbeat())
            self.stats.heartbeats += 1
            self._next_heartbeat += 1_000_000
        block = self.source.take(t_usec, self.config)
        if block is not None and len(block):
            rows = self._stream_rows(block)
            self.stats.samples_emitted += rows.size
            self.emitted_since_boot += rows.size
            if not self.connected:
                self.stats.dropped_disconnected += rows.size
            else:
                self.samples.push(rows)
                excess = len(self.samples) - self.capacity
                if excess > 0:
                    self.samples.pop(excess)
                    self.stats.dropped_overflow += excess
                    self._unreported_drops += excess
        self.now_usec = t_usec
        if self._unreported_drops and t_usec - self._last_report_usec >= 1_000_000 and self.connected:
            self._queue(mavlink.MAVLink_statustext_message(
                mavlink.MAV_SEVERITY_WARNING,
                f"tx buffer full: dropped {self._unreported_drops} samples".encode(), 0, 0))
            self._unreported_drops = 0
            self._last_report_usec = t_usec

    def _stream_rows(self, block: Recording) -> np.ndarray:
        """The samples of a block that the message interval selects, as wire rows."""
        if self.interval_usec == -1:
            return np.zeros(0, IMU_DTYPE)
        rows = imu_rows(block)
        if self.interval_usec is None:
            return rows
        every = max(1, int(round(self.interval_usec / self.config.period_usec)))
        index = self._phase + np.arange(rows.size)
        self._phase = int((self._phase + rows.size) % every)
        return rows[index % every == 0]

    def disconnect(self) -> None:
        """The port vanished: what was buffered is lost, and so is what comes until it returns."""
        self.stats.dropped_disconnected += self.samples.clear()
        self.control.clear()
        self.connected = False

    def reconnect(self) -> None:
        self.connected = True
        self.decoder = StreamDecoder()

    # --- the wire -------------------------------------------------------------------------

    def outgoing(self, budget_bytes: int) -> Outgoing | None:
        """Frames for at most about budget_bytes: control messages first, then samples."""
        frames: list[bytes] = []
        for _ in range(len(self.control)):
            frames.append(self.encoder.encode(self.control.popleft()))
        k = max(0, (budget_bytes - sum(map(len, frames))) // IMU_FRAME_BYTES)
        if k == 0 and not frames and budget_bytes > 0:
            k = 1  # room for part of a frame: send one, the transport keeps the rest
        rows = self.samples.pop(k)
        if not frames and rows.size == 0:
            return None
        ctrl_ends = np.cumsum([len(f) for f in frames], dtype=np.int64)
        data = b"".join(frames)
        imu_ends = np.zeros(0, np.int64)
        if rows.size:
            if self.naive_clock:
                rows = rows.copy()
                rows["time_usec"] %= np.uint64(2**32)
            seq0 = self.encoder.seq
            seqs = (seq0 + np.arange(rows.size)) & 0xFF
            buf, ends = codec.pack_records(rows.view(np.uint8).reshape(rows.size, -1),
                                           np.full(rows.size, HIGHRES_IMU), seqs,
                                           BOARD_SYSTEM, BOARD_COMPONENT, ends=True)
            self.encoder.mav.seq = int(seq0 + rows.size) & 0xFF
            imu_ends = ends + len(data)
            data += buf.tobytes()
        return Outgoing(data, np.concatenate([ctrl_ends, imu_ends]),
                        np.concatenate([np.zeros(len(frames), bool), np.ones(rows.size, bool)]))

    def receive(self, data: bytes) -> None:
        for msg in self.decoder.feed(data):
            self.handle(msg)

    # --- messages -------------------------------------------------------------------------

    def handle(self, msg) -> None:
        kind = msg.get_type()
        self.stats.received[kind] = self.stats.received.get(kind, 0) + 1
        handler = getattr(self, "_on_" + kind.lower(), None)
        if handler is not None:
            handler(msg)

    @staticmethod
    def _for_me(msg) -> bool:
        return (getattr(msg, "target_system", 0) in (0, BOARD_SYSTEM)
                and getattr(msg, "target_component", 0) in (0, BOARD_COMPONENT))

    def _param_value(self, name: str):
        return param_table.param_value_message(name, self.params[name])

    def _on_param_request_list(self, msg) -> None:
        if self._for_me(msg):
            for p in param_table.PARAMS:
                self._queue(self._param_value(p.name))

    def _on_param_request_read(self, msg) -> None:
        if not self._for_me(msg):
            return
        if msg.param_index >= 0:
            if msg.param_index < len(param_table.PARAMS):
                self._queue(self._param_value(param_table.PARAMS[msg.param_index].name))
            return
        name = param_table.decode_param_id(msg.param_id)
        if name in param_table.BY_NAME:
            self._queue(self._param_value(name))
        else:
            self._status(mavlink.MAV_SEVERITY_WARNING, f"unknown parameter {name}")

    def _on_param_set(self, msg) -> None:
        if not self._for_me(msg):
            return
        name = param_table.decode_param_id(msg.param_id)
        try:
            value = param_table.get(name).validate(msg.param_value)
            if name in SENSOR_PARAMS and self.source.kind == "replay":
                raise ParamError(f"{name} is fixed by the recording being replayed")
        except ParamError as exc:
            self.stats.param_rejects += 1
            self._status(mavlink.MAV_SEVERITY_WARNING, str(exc))
            if name in param_table.BY_NAME:
                self._queue(self._param_value(name))  # the unchanged value tells the sender
            return
        self.params[name] = value
        if name in SENSOR_PARAMS:
            self.config = SensorConfig.from_params(self.params)
            self.source.restart_schedule(self.now_usec, self.config)
        if name == "IMU_TX_BUF" and len(self.samples) > self.capacity:
            excess = len(self.samples) - self.capacity
            self.samples.pop(excess)
            self.stats.dropped_overflow += excess
            self._unreported_drops += excess
        self._queue(self._param_value(name))

    def _on_timesync(self, msg) -> None:
        if msg.tc1 == 0:
            self._queue(mavlink.MAVLink_timesync_message(self.now_usec * 1000, msg.ts1))

    def _on_command_long(self, msg) -> None:
        self._command(msg, msg.param1, msg.param2)

    def _on_command_int(self, msg) -> None:
        self._command(msg, msg.param1, msg.param2)

    def _command(self, msg, p1: float, p2: float) -> None:
        if not self._for_me(msg):
            return
        cmd = msg.command
        self.stats.commands[cmd] = self.stats.commands.get(cmd, 0) + 1
        reply = []
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(int(p1), p2)
        elif cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            result, reply = self._get_interval(int(p1))
        elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            result, reply = self._request_message(int(p1), p2)
        elif cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result, reply = mavlink.MAV_RESULT_ACCEPTED, [self._autopilot_version()]
        elif cmd == mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            if int(p1) == 1:
                result = mavlink.MAV_RESULT_ACCEPTED
                self.reboot_pending = True
            elif int(p1) == 0:
                result = mavlink.MAV_RESULT_ACCEPTED
            else:
                result = mavlink.MAV_RESULT_UNSUPPORTED  # no shutdown or bootloader from here
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        self._queue(mavlink.MAVLink_command_ack_message(
            cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
        for m in reply:
            self._queue(m)

    def _set_interval(self, msgid: int, interval_us: float) -> int:
        if msgid != HIGHRES_IMU:
            return mavlink.MAV_RESULT_DENIED
        was_off = self.interval_usec == -1
        if interval_us == -1:
            self.interval_usec = -1
            self.source.pause()
        elif interval_us == 0:
            self.interval_usec = None
        elif interval_us > 0:
            self.interval_usec = max(int(interval_us), self.config.period_usec)
            self._phase = 0
        else:
            return mavlink.MAV_RESULT_DENIED
        if was_off and self.interval_usec != -1:
            self.source.resume(self.now_usec)
        return mavlink.MAV_RESULT_ACCEPTED

    @property
    def streaming(self) -> bool:
        return self.interval_usec != -1

    def stream_interval_usec(self) -> int:
        """The HIGHRES_IMU interval as MESSAGE_INTERVAL reports it (-1 when off)."""
        if self.interval_usec is None:
            return self.config.period_usec
        if self.interval_usec == -1:
            return -1
        every = max(1, int(round(self.interval_usec / self.config.period_usec)))
        return every * self.config.period_usec

    def _get_interval(self, msgid: int):
        if msgid == HIGHRES_IMU:
            interval = self.stream_interval_usec()
        elif msgid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            interval = 1_000_000
        else:
            interval = 0  # not available
        return mavlink.MAV_RESULT_ACCEPTED, [mavlink.MAVLink_message_interval_message(msgid, interval)]

    def _request_message(self, msgid: int, p2: float):
        if msgid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return mavlink.MAV_RESULT_ACCEPTED, [self._autopilot_version()]
        if msgid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return mavlink.MAV_RESULT_ACCEPTED, [self._heartbeat()]
        if msgid == mavlink.MAVLINK_MSG_ID_PARAM_VALUE:
            index = int(p2)
            if 0 <= index < len(param_table.PARAMS):
                return mavlink.MAV_RESULT_ACCEPTED, [self._param_value(param_table.PARAMS[index].name)]
            return mavlink.MAV_RESULT_DENIED, []
        if msgid == mavlink.MAVLINK_MSG_ID_MESSAGE_INTERVAL:
            return self._get_interval(int(p2))
        return mavlink.MAV_RESULT_DENIED, []

    def _status(self, severity: int, text: str) -> None:
        self._queue(mavlink.MAVLink_statustext_message(severity, text[:50].encode(), 0, 0))

    def _heartbeat(self):
        state = mavlink.MAV_STATE_ACTIVE if self.interval_usec != -1 else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GENERIC, mavlink.MAV_AUTOPILOT_GENERIC,
                                                 0, self.emitted_since_boot & 0xFFFFFFFF, state, 3)

    def _autopilot_version(self):
        major, minor, patch = FIRMWARE_VERSION
        version = (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT)
        uid = int.from_bytes(self.serial[:8], "little")
        return mavlink.MAVLink_autopilot_version_message(
            caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, USB_VENDOR_ID, USB_PRODUCT_ID, uid,
            list(self.serial) + [0, 0])

    def describe(self) -> dict:
        """Device identity for manifests: what AUTOPILOT_VERSION says."""
        return {"serial": self.serial.hex(), "uid": int.from_bytes(self.serial[:8], "little"),
                "firmware_version": ".".join(map(str, FIRMWARE_VERSION)),
                "vendor_id": USB_VENDOR_ID, "product_id": USB_PRODUCT_ID}
