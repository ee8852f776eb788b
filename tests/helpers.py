"""Helpers shared by the tests (a module, not conftest.py, so any test can import it)."""

import fcntl
import importlib.util
import os
import pickle
import shutil

import numpy as np

from protocol import Recording
from protocol.recording import IMU_FIELDS, MAG_FIELDS

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def repo_module(path: str, name: str):
    """The project's file at path (from the repository's root: setup.py, a script) as a module
    named name, loaded afresh (it is not a package's module the tests could import)."""
    spec = importlib.util.spec_from_file_location(name, os.path.join(REPO, path))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def make_recording(n=500, rate_hz=100.0, truth=True, seed=0, t0_usec=1_000_000, meta=None):
    """A small synthetic recording (random but finite values) for file round trips."""
    rng = np.random.default_rng(seed)
    t = t0_usec + np.round(np.arange(n) * 1e6 / rate_hz).astype(np.int64)
    fields = np.full(n, IMU_FIELDS, np.uint16)
    fields[1::2] &= ~np.uint16(MAG_FIELDS)  # magnetometer at half rate
    q = None
    if truth:
        q = rng.normal(size=(n, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        q[n // 3:n // 3 + 5] = np.nan  # a truth dropout
    return Recording(time_usec=t, gyro=rng.normal(0, 0.1, (n, 3)),
                     accel=rng.normal(0, 0.1, (n, 3)) + [0, 0, -9.81],
                     mag=rng.normal(0, 0.01, (n, 3)) + [0.2, 0.0, 0.4],
                     temperature=25 + rng.normal(0, 0.1, n), fields_updated=fields, truth_q=q,
                     meta=meta if meta is not None else {"params": {"IMU_ODR_HZ": rate_hz}})


def script(name):
    """The installed console script ``name`` of this environment, as an argv prefix."""
    import sysconfig

    path = os.path.join(sysconfig.get_path("scripts"), name)
    assert os.path.exists(path), f"{name} is not installed: pip install -e '.[test]'"
    return [path]


def ideal_recording(scenario="thesis", duration_s=60.0, rate_hz=100.0, field=None, mag=True,
                    angles=None):
    """Noise-free sensors (inverse kinematics of a firmware_emu scenario, by name or itself, or of
    constant angles (roll, pitch, yaw) in rad) with truth: the oracle for the measurement models
    and filters."""
    from firmware_emu.motion import SCENARIOS, EarthField, Scenario, kinematics

    field = field or EarthField()
    if angles is not None:
        def const(t, a=angles):
            z = np.zeros_like(t)
            return z + a[0], z + a[1], z + a[2]
        sc = Scenario("constant", "constant attitude", const)
    else:
        sc = scenario if isinstance(scenario, Scenario) else SCENARIOS[scenario]
    n = int(round(duration_s * rate_hz))
    t_usec = np.round(np.arange(n) * 1e6 / rate_hz).astype(np.int64)
    k = kinematics(sc, t_usec * 1e-6, field)
    fields = np.full(n, IMU_FIELDS, np.uint16)
    if not mag:
        fields &= ~np.uint16(MAG_FIELDS)
    return Recording(time_usec=t_usec, gyro=k.omega_body, accel=k.specific_force,
                     mag=k.field_body if mag else np.zeros((n, 3)), temperature=np.full(n, 25.0),
                     fields_updated=fields, truth_q=k.q)


class Bench:
    """The emulated board's firmware driven the way a host drives it, without a pty: MAVLink
    messages in through its USB side, the frames it writes decoded by our StreamDecoder."""

    def __init__(self, source=None, **board_options):
        from firmware_emu.board import Board
        from firmware_emu.sources import SimSource
        from protocol import Encoder, StreamDecoder
        from protocol.codec import HOST_COMPONENT, HOST_SYSTEM

        self.board = Board(source or SimSource("stationary"), **board_options)
        self.native = self.board.native
        self.encoder = Encoder(HOST_SYSTEM, HOST_COMPONENT)
        self.decoder = StreamDecoder()
        self._to_board = bytearray()
        self.wire = bytearray()  # every byte the firmware wrote

    def send(self, *msgs) -> None:
        for msg in msgs:
            self.give(self.encoder.encode(msg))

    def give(self, data: bytes) -> None:
        """Bytes for the board, handed over as its USB side takes them (when run)."""
        self._to_board += data

    def run(self, seconds: float) -> list:
        """Run the board for `seconds` of device time, reading everything: the messages."""
        until = self.native.now_usec + int(seconds * 1e6)
        out = []
        while self._to_board:  # more than its receive buffer holds: a millisecond at a time
            del self._to_board[:self.native.give(bytes(self._to_board))]
            out.append(self.board.collect(min(until, self.native.now_usec + 1000))[0])
        out.append(self.board.collect(until)[0])
        data = b"".join(out)
        self.wire += data
        return self.decoder.feed(data) + self.decoder.idle()  # all it sent meanwhile

    def command(self, command, *params, seconds: float = 0.05, long: bool = True):
        """A COMMAND_LONG (or COMMAND_INT) and what came back: (ACK, other messages)."""
        from pymavlink.dialects.v20 import common as mavlink

        p = list(params) + [0.0] * (7 - len(params))
        if long:
            self.send(mavlink.MAVLink_command_long_message(1, 200, command, 0, *p))
        else:
            self.send(mavlink.MAVLink_command_int_message(1, 200, 0, command, 0, 0, *p[:4],
                                                          int(p[4]), int(p[5]), p[6]))
        msgs = self.run(seconds)
        acks = [m for m in msgs if m.get_type() == "COMMAND_ACK" and m.command == command]
        assert len(acks) == 1, f"{len(acks)} COMMAND_ACKs for command {command}"
        return acks[0], msgs


def received_messages(n: int) -> dict:
    """What a board is sent, to measure what it costs: name -> (bytes, how many): n parameter reads,
    n commands, and garbage (with no 0xFD or 0xFE to start a frame), 100 bytes per n."""
    from pymavlink.dialects.v20 import common as mavlink
    from protocol import Encoder
    from protocol.codec import HOST_COMPONENT, HOST_SYSTEM

    enc = Encoder(HOST_SYSTEM, HOST_COMPONENT)
    reads = b"".join(enc.encode(mavlink.MAVLink_param_request_read_message(1, 200, b"", k % 7)) for k in range(n))
    commands = b"".join(enc.encode(mavlink.MAVLink_command_long_message(
        1, 200, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 0, 105, 0, 0, 0, 0, 0, 0)) for _ in range(n))
    garbage = bytes((k * 37 + 11) % 256 for k in range(100 * n)).replace(b"\xfd", b"\0").replace(b"\xfe", b"\0")
    return {"PARAM_REQUEST_READ answered by PARAM_VALUE": (reads, n),
            "COMMAND_LONG answered by COMMAND_ACK + MESSAGE_INTERVAL": (commands, n),
            "a byte of garbage": (garbage, len(garbage))}


def arm_message_cost(image, data: bytes, seconds: float = 0.5):
    """What the bytes `data` (messages, garbage) cost the ARM image: its cycles and instructions
    over `seconds` with them, less the same time without them (the stream off)."""
    from firmware_emu import arm

    def run(with_data):
        bench = Bench()
        cpu = arm.ArmCpu(image, bench.native)
        bench.run(0.5)
        cpu.counting(True)
        if with_data:
            bench.give(data)
        bench.run(seconds)
        return cpu.cost
    base, loaded = run(False), run(True)
    return loaded.cycles - base.cycles, loaded.instructions - base.instructions


def on_the_chip_clock(native, t, jitter_us=5, every=1) -> bool:
    """Whether the sample times t (us) are `every` periods of the board's MPU-9250 apart: its own
    clock against the MCU's crystal (native.chip_config()), to the data-ready interrupt's jitter
    (modulo 2^32, for a naive build's)."""
    period = every * native.chip_config().imu_period_usec
    steps = np.diff(np.asarray(t, dtype=np.int64)) % 2**32
    return bool(steps.size and np.abs(steps - period).max() <= jitter_us)


def of_type(msgs, kind):
    return [m for m in msgs if m.get_type() == kind]


def streaming(**board_options) -> "Bench":
    """A Bench whose board was asked for its HIGHRES_IMU stream (every sample) and has streamed for
    half a second."""
    from pymavlink.dialects.v20 import common as mavlink

    bench = Bench(**board_options)
    bench.send(mavlink.MAVLink_command_long_message(1, 200, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                    mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 0, 0, 0, 0, 0, 0))
    bench.run(0.5)
    return bench


def run_folder(tmp_path_factory):
    """A folder shared by every worker of this run (the workers' own base folders are in it)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


def made_once(tmp_path_factory, name: str, make):
    """``make(folder)`` once for the whole run, into a folder of the run's that every worker shares
    (the first worker that needs it makes it, under a lock, and the others wait for it); what it
    returned, unpickled, for each. For inputs that are the same whoever makes them (a seeded
    simulation, a build) and that the tests only read: made once rather than once per worker. A
    make that failed leaves nothing, so the next worker that needs it tries again (and fails as
    the test would)."""
    root = run_folder(tmp_path_factory)
    folder, made = root / "shared" / name, root / "shared" / f"{name}.pickle"
    (root / "shared").mkdir(exist_ok=True)
    with open(root / "shared" / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not made.exists():
            shutil.rmtree(folder, ignore_errors=True)  # what a failed make left
            folder.mkdir()
            made.write_bytes(pickle.dumps(make(folder)))
    return pickle.loads(made.read_bytes())
