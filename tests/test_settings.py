"""The parameters kept in the board's flash row (MAV_CMD_PREFLIGHT_STORAGE): the firmware on the
emulated board driven directly (stores, loads, resets, boots on every kind of row, a store at
1 kHz that costs no sample), then razor-emu processes behind real ptys spoken to by pymavlink
with the row in a real file across power cycles, and razor-log's manifest."""

import json
import signal
import subprocess
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from firmware_emu import nvm
from helpers import Bench, of_type, script
from protocol import params
from protocol.codec import HOST_COMPONENT, HOST_SYSTEM
from protocol.manifest import read_manifest

STORAGE = mavlink.MAV_CMD_PREFLIGHT_STORAGE
START = mavlink.MAVLink_command_long_message(1, 200, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                             mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 0, 0, 0, 0, 0, 0)
GCS_HEARTBEAT = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)


def param_set(name, value):
    return mavlink.MAVLink_param_set_message(1, 200, name.encode(), value, params.get(name).type)


def settings_texts(msgs):
    return [params.settings_said(m.text) for m in of_type(msgs, "STATUSTEXT") if params.settings_said(m.text)]


def values(bench):
    bench.send(mavlink.MAVLink_param_request_list_message(1, 200))
    return {params.decode_param_id(m.param_id): m.param_value for m in of_type(bench.run(0.2), "PARAM_VALUE")}


def corrupt(row: bytes) -> bytes:
    broken = bytearray(row)
    broken[20] ^= 0x04  # one bit of a value: the CRC no longer matches
    return bytes(broken)


# --- the row, and boot ------------------------------------------------------------------------

def test_the_firmware_writes_the_row_the_layout_describes():
    """Two implementations of the row (settings.c, firmware_emu.nvm) agree byte for byte."""
    bench = Bench()
    bench.send(param_set("IMU_ODR_HZ", 200), param_set("MAG_BITS", 14))
    bench.run(0.3)
    ack, _ = bench.command(STORAGE, 1, seconds=0.2)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    row = bench.native.nvm_row()
    expected = {**params.defaults(), "IMU_ODR_HZ": 200.0, "MAG_BITS": 14.0}
    assert nvm.decode_row(row) == {"state": "valid", "stores": 1, "params": expected}
    assert row == nvm.encode_row(expected, stores=1)
    assert row[nvm.HEADER.size + 4 * len(params.PARAMS) + 2:] == b"\xff" * (256 - 44)  # one page written
    assert bench.native.nvm_counters()["pages"] == 1


def test_a_whole_row_of_this_table_is_loaded_at_boot_and_nothing_said():
    row = nvm.encode_row({"IMU_ODR_HZ": 500, "IMU_GYRO_FSR": 250}, stores=7)
    bench = Bench(nvm=row)
    bench.send(GCS_HEARTBEAT)
    msgs = bench.run(3.0)
    assert not settings_texts(msgs)  # loaded: no warning
    assert values(bench) == {**params.defaults(), "IMU_ODR_HZ": 500.0, "IMU_GYRO_FSR": 250.0}
    assert bench.native.chip_config().imu_nominal_usec == 2000  # the driver took it
    ack, msgs = bench.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_STATUSTEXT)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert [t["text"] for t in settings_texts(msgs)] == [params.SETTINGS_FLASH]


@pytest.mark.parametrize("kind", ["no row", "corrupt", "other table", "fewer parameters", "a value not allowed"])
def test_any_other_row_boots_on_the_defaults_and_says_why_once(kind):
    stored = {"IMU_ODR_HZ": 500.0}
    row = {"no row": nvm.ERASED,
           "corrupt": corrupt(nvm.encode_row(stored)),
           "other table": nvm.encode_row(stored, digest=params.table_digest() ^ 1),
           "fewer parameters": nvm.encode_row(stored, names=tuple(p.name for p in params.PARAMS[:-1])),
           "a value not allowed": nvm.encode_row({"IMU_ODR_HZ": 333.0})}[kind]
    why = {"fewer parameters": "other table", "a value not allowed": "corrupt"}.get(kind, kind)
    bench = Bench(nvm=row)
    assert not of_type(bench.run(2.0), "STATUSTEXT")  # nobody has talked: nothing said to the void
    bench.send(GCS_HEARTBEAT)
    msgs = bench.run(8.0)
    said = of_type(msgs, "STATUSTEXT")
    assert len(said) == 1 and params.settings_said(said[0].text) == {
        "from": "defaults", "why": why, "set_by_host": False, "text": params.SETTINGS_DEFAULTS + params.SETTINGS_WHY[why]}
    severity = mavlink.MAV_SEVERITY_NOTICE if why == "no row" else mavlink.MAV_SEVERITY_WARNING
    assert said[0].severity == severity
    assert values(bench) == params.defaults()
    assert bench.native.nvm_row() == row  # the board leaves a row it does not load as it was
    assert bench.native.counters()["settings_writes"] == 0


# --- PREFLIGHT_STORAGE --------------------------------------------------------------------------

def test_read_and_reset_do_what_they_say():
    bench = Bench(nvm=nvm.encode_row({"IMU_ODR_HZ": 200}, stores=3))
    bench.send(START, param_set("IMU_GYRO_FSR", 500))
    msgs = bench.run(0.5)
    assert not settings_texts(msgs)
    ack, msgs = bench.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_STATUSTEXT)
    assert settings_texts(msgs)[0]["text"] == params.SETTINGS_FLASH + params.SETTINGS_SET_BY_HOST
    # 0: the row's values back (announced), the host's change undone; nothing written
    ack, msgs = bench.command(STORAGE, 0)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert [(params.decode_param_id(m.param_id), m.param_value) for m in of_type(msgs, "PARAM_VALUE")] == [
        ("IMU_GYRO_FSR", 2000.0)]
    assert values(bench)["IMU_GYRO_FSR"] == 2000.0 and values(bench)["IMU_ODR_HZ"] == 200.0
    # 1 with the values stored already: accepted, no wear
    ack, _ = bench.command(STORAGE, 1)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and bench.native.counters()["settings_writes"] == 0
    # 2: the defaults, announced, and the row erased
    ack, msgs = bench.command(STORAGE, 2, seconds=0.3)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert {params.decode_param_id(m.param_id) for m in of_type(msgs, "PARAM_VALUE")} == {"IMU_ODR_HZ"}
    assert values(bench) == params.defaults()
    assert bench.native.nvm_row() == nvm.ERASED and bench.native.counters()["settings_writes"] == 1
    ack, msgs = bench.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_STATUSTEXT)
    assert settings_texts(msgs)[0]["why"] == "reset"
    # 0 with no row: refused, and why
    ack, msgs = bench.command(STORAGE, 0)
    assert ack.result == mavlink.MAV_RESULT_FAILED
    assert [m.text for m in of_type(msgs, "STATUSTEXT")] == [params.SETTINGS_NOT_LOADED + params.SETTINGS_WHY["no row"]]
    # stored anew: the wear count goes on from the row's (3), not from the erase
    bench.send(param_set("IMU_ODR_HZ", 50))
    bench.run(0.2)
    ack, _ = bench.command(STORAGE, 1, seconds=0.3)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and nvm.decode_row(bench.native.nvm_row())["stores"] == 4


@pytest.mark.parametrize("p1, result", [(3, mavlink.MAV_RESULT_UNSUPPORTED), (4, mavlink.MAV_RESULT_UNSUPPORTED),
                                        (5, mavlink.MAV_RESULT_DENIED), (-1, mavlink.MAV_RESULT_DENIED),
                                        (0.5, mavlink.MAV_RESULT_DENIED), (float("nan"), mavlink.MAV_RESULT_DENIED)])
def test_other_storage_actions_are_refused_and_change_nothing(p1, result):
    bench = Bench(nvm=nvm.encode_row({"IMU_ODR_HZ": 200}))
    bench.send(param_set("IMU_ODR_HZ", 50))
    bench.run(0.3)
    ack, _ = bench.command(STORAGE, p1, 1)
    assert ack.result == result
    assert values(bench)["IMU_ODR_HZ"] == 50.0 and nvm.decode_row(bench.native.nvm_row())["params"]["IMU_ODR_HZ"] == 200.0


def test_a_second_store_while_the_first_waits_is_rejected_for_now():
    bench = Bench()
    bench.send(START, param_set("IMU_ODR_HZ", 1000))
    bench.run(0.5)
    bench.send(mavlink.MAVLink_command_long_message(1, 200, STORAGE, 0, 1, 0, 0, 0, 0, 0, 0),
               mavlink.MAVLink_command_long_message(1, 200, STORAGE, 0, 1, 0, 0, 0, 0, 0, 0))
    acks = [m.result for m in of_type(bench.run(0.3), "COMMAND_ACK")]
    assert acks == [mavlink.MAV_RESULT_TEMPORARILY_REJECTED, mavlink.MAV_RESULT_ACCEPTED]  # the first when written
    assert bench.native.counters()["settings_writes"] == 1


# --- the stall ------------------------------------------------------------------------------------

@pytest.mark.parametrize("rate, stores", [(1000, 24), (500, 8), (200, 4), (100, 4)])
def test_a_store_costs_no_sample(rate, stores):
    """The CPU stalls 8.5 ms (a row erase and one page) while the chips sample: every sample the
    stream emitted is sent, one period after the one before on the chip's own clock, none skipped,
    the FIFO never reset, no magnetometer reading overwritten; the samples whose INT edges the
    stall hid are among those timed by the period. Each store at another phase of the sample
    clock (a board of its own, its seed and start)."""
    for seed in range(stores):
        bench = Bench(params={"IMU_ODR_HZ": rate}, stream_on_boot=True, seed=100 + seed)
        bench.send(param_set("IMU_GYRO_FSR", 500))
        bench.run(1.0 + seed * 0.000737)
        before = bench.native.counters()
        ack, msgs = bench.command(STORAGE, 1, seconds=0.5)
        c = bench.native.counters()
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED and c["settings_writes"] == 1
        stall = bench.native.nvm_counters()
        assert stall["stall_ns"] == 8_500_000
        d = {k: c[k] - before[k] for k in c}
        assert d["samples_emitted"] == d["samples_sent"] + d["samples_pending"] and d["samples_sent"] > 0.45 * rate
        assert d["skipped_sensor"] == d["imu_lost"] == d["imu_fifo_resets"] == d["dropped_overflow"] == 0
        assert d["mag_overruns"] == 0, seed
        # the hidden ones, and those the chip wrote during the last read before the stall (their
        # stamps let go, so that every sample without one is older than every sample with one)
        assert 0 <= d["imu_unstamped"] - stall["edges_unseen"] <= 2 and stall["edges_unseen"] >= int(8.5e-3 * rate) - 1
        samples = of_type(msgs, "HIGHRES_IMU")
        t = np.array([m.time_usec for m in samples], dtype=np.int64)
        period = bench.native.chip_config().imu_period_usec
        assert (np.diff([m.get_seq() for m in msgs]) % 256 == 1).all()  # every frame the board sent, in order
        assert np.abs(np.diff(t) - period).max() <= 25, seed  # the interrupt's jitter; the hidden ones by the period
        assert bench.native.hw_counters()["fifo_bytes_lost"] == 0


def test_with_the_sensor_missing_a_store_goes_at_once():
    from firmware_emu.faults import parse_faults

    bench = Bench(faults=parse_faults("imu=absent"))
    bench.send(param_set("IMU_ODR_HZ", 200))
    bench.run(0.3)
    ack, _ = bench.command(STORAGE, 1, seconds=0.02)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert nvm.decode_row(bench.native.nvm_row())["params"]["IMU_ODR_HZ"] == 200.0


def test_a_stored_row_survives_a_reboot():
    bench = Bench()
    bench.send(START, param_set("IMU_ODR_HZ", 250))
    bench.run(0.5)
    assert bench.command(STORAGE, 1, seconds=0.3)[0].result == mavlink.MAV_RESULT_ACCEPTED
    bench.send(param_set("IMU_ODR_HZ", 50))
    bench.run(0.2)
    bench.command(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1)
    bench.run(1.0)
    assert bench.native.reboots == 1 and values(bench)["IMU_ODR_HZ"] == 250.0


# --- razor-emu --nvm: real processes, ptys, files -----------------------------------------------------

class Emu:
    """razor-emu in its own process, spoken to by pymavlink as a ground station would."""

    def __init__(self, tmp_path, *args):
        self.link = str(tmp_path / f"tty{time.monotonic_ns()}")
        self.stats = str(tmp_path / "stats.json")
        self.proc = subprocess.Popen(script("razor-emu") + ["--scenario", "stationary", "--link", self.link,
                                                           "--stats", self.stats, *args],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        port = self.proc.stdout.readline().strip()
        assert port == self.link, self.proc.stderr.read()
        self.conn = mavutil.mavlink_connection(port, baud=115200, dialect="common", source_system=HOST_SYSTEM,
                                               source_component=HOST_COMPONENT)
        assert self.conn.wait_heartbeat(timeout=5) is not None

    def command(self, command, *p, timeout=3.0):
        p = list(p) + [0.0] * (7 - len(p))
        self.conn.mav.command_long_send(1, 200, command, 0, *p)
        return self.recv("COMMAND_ACK", timeout, lambda m: m.command == command)

    def recv(self, kind, timeout=3.0, cond=lambda m: True):
        end = time.time() + timeout
        while time.time() < end:
            msg = self.conn.recv_match(type=kind, blocking=True, timeout=0.2)
            if msg is not None and cond(msg):
                return msg
        raise AssertionError(f"no {kind} within {timeout} s")

    def param(self, name):
        self.conn.mav.param_request_read_send(1, 200, name.encode(), -1)
        return self.recv("PARAM_VALUE", cond=lambda m: m.param_id == name).param_value

    def stop(self) -> dict:
        self.conn.close()
        self.proc.send_signal(signal.SIGTERM)
        _, err = self.proc.communicate(timeout=20)
        assert self.proc.returncode == 0, err
        with open(self.stats) as f:
            return json.load(f)


def test_a_stored_setting_survives_a_power_cycle_of_razor_emu(tmp_path):
    row_file = tmp_path / "board.nvm"
    emu = Emu(tmp_path, "--nvm", str(row_file))
    assert row_file.read_bytes() == nvm.ERASED  # created erased at start
    emu.conn.param_set_send("IMU_ODR_HZ", 200, mavlink.MAV_PARAM_TYPE_UINT16)
    assert emu.recv("PARAM_VALUE", cond=lambda m: m.param_id == "IMU_ODR_HZ").param_value == 200
    assert emu.command(STORAGE, 1).result == mavlink.MAV_RESULT_ACCEPTED
    time.sleep(0.3)  # the emulator writes the file within a turn of its loop
    assert nvm.decode_row(row_file.read_bytes())["params"]["IMU_ODR_HZ"] == 200.0
    emu.conn.param_set_send("IMU_ODR_HZ", 50, mavlink.MAV_PARAM_TYPE_UINT16)  # not stored
    emu.recv("PARAM_VALUE", cond=lambda m: m.param_id == "IMU_ODR_HZ" and m.param_value == 50)
    stats = emu.stop()
    assert stats["nvm"]["file"] == str(row_file) and stats["nvm"]["erases"] == 1 and stats["nvm"]["save_errors"] == 0

    again = Emu(tmp_path, "--nvm", str(row_file))  # a new process: the board powered on again
    assert again.param("IMU_ODR_HZ") == 200
    again.conn.mav.command_long_send(1, 200, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, mavlink.MAVLINK_MSG_ID_STATUSTEXT,
                                     0, 0, 0, 0, 0, 0)
    said = again.recv("STATUSTEXT", cond=lambda m: params.settings_said(m.text) is not None)
    assert said.text == params.SETTINGS_FLASH
    again.stop()


@pytest.mark.parametrize("kind", ["corrupt", "other table"])
def test_razor_emu_with_a_bad_row_boots_on_the_defaults_with_one_statustext(tmp_path, kind):
    row = nvm.encode_row({"IMU_ODR_HZ": 500})
    row = corrupt(row) if kind == "corrupt" else nvm.encode_row({"IMU_ODR_HZ": 500}, digest=0x12345678)
    row_file = tmp_path / "board.nvm"
    row_file.write_bytes(row)
    emu = Emu(tmp_path, "--nvm", str(row_file))
    emu.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    texts, end = [], time.time() + 4.0
    while time.time() < end:
        msg = emu.conn.recv_match(type="STATUSTEXT", blocking=True, timeout=0.2)
        if msg is not None:
            texts.append(msg.text)
    assert texts == [params.SETTINGS_DEFAULTS + params.SETTINGS_WHY[kind]]
    assert emu.param("IMU_ODR_HZ") == params.get("IMU_ODR_HZ").default
    emu.stop()
    assert row_file.read_bytes() == row


def test_storing_at_1_khz_over_the_pty_loses_nothing(tmp_path):
    emu = Emu(tmp_path, "--nvm", str(tmp_path / "board.nvm"), "--rate", "1000")
    emu.conn.param_set_send("IMU_GYRO_FSR", 500, mavlink.MAV_PARAM_TYPE_UINT16)  # something to store
    emu.recv("PARAM_VALUE", cond=lambda m: m.param_id == "IMU_GYRO_FSR" and m.param_value == 500)
    emu.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 0)
    samples, seqs, ack, end = [], [], None, None
    deadline = time.time() + 20
    while (end is None or time.time() < end) and time.time() < deadline:
        msg = emu.conn.recv_match(blocking=True, timeout=0.2)
        if msg is None or msg.get_srcSystem() != 1:
            continue
        seqs.append(msg.get_seq())
        if msg.get_type() == "HIGHRES_IMU":
            samples.append(msg)
            if len(samples) == 1000:
                emu.conn.mav.command_long_send(1, 200, STORAGE, 0, 1, 0, 0, 0, 0, 0, 0)
        elif msg.get_type() == "COMMAND_ACK" and msg.command == STORAGE:
            ack, end = msg, time.time() + 1.0
    stats = emu.stop()
    assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert stats["nvm"]["stall_ns"] == 8_500_000 and stats["firmware"]["settings_writes"] == 1
    t = np.array([m.time_usec for m in samples], dtype=np.int64)
    period = stats["hardware_model"]["imu_period_us"]
    assert len(samples) > 1500 and np.abs(np.diff(t) - period).max() <= 25
    assert (np.diff(seqs) % 256 == 1).all()  # no frame lost on the way either
    dropped = stats["samples_dropped"]  # none on the board: neither the FIFO nor the ring lost one;
    assert dropped["sensor"] == dropped["overflow"] == 0 and stats["samples_damaged"] == 0
    assert dropped["total"] == dropped["disconnected"]  # only what the pty held unread when the test unplugged it


@pytest.mark.parametrize("what, message", [
    ("missing folder", "folder {tmp}/nowhere does not exist"),
    ("a folder", "is a folder"),
    ("wrong size", "100 bytes, not a flash row (256 bytes"),
    ("a recording", "is a recording"),
    ("unwritable", "cannot write"),
])
def test_bad_nvm_input_gets_one_line(tmp_path, what, message):
    (tmp_path / "short.nvm").write_bytes(b"\0" * 100)
    (tmp_path / "r.tlog").write_bytes(b"")
    path = {"missing folder": tmp_path / "nowhere" / "x.nvm", "a folder": tmp_path,
            "wrong size": tmp_path / "short.nvm", "a recording": tmp_path / "r.tlog",
            "unwritable": "/proc/self/board.nvm"}[what]  # a folder nobody, root neither, can add a file to
    for argv, prog in ((script("razor-emu") + ["--scenario", "stationary", "--nvm", str(path)], "razor-emu"),
                       (script("razor-log") + ["--scenario", "stationary", "--seconds", "1", "--out",
                                               str(tmp_path / "out"), "--nvm", str(path)], "razor-log")):
        result = subprocess.run(argv, capture_output=True, text=True, timeout=60)
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 2, result.stderr
        assert len(lines) == 1 and lines[0].startswith(f"{prog}: error:"), result.stderr
        assert message.format(tmp=tmp_path) in lines[0]
        assert "Traceback" not in result.stderr
    assert not (tmp_path / "out.tlog").exists()


# --- razor-log: where the recorded settings came from ---------------------------------------------

@pytest.mark.parametrize("row, rate, source, why", [
    ("stored", None, "flash", None),
    ("stored", "250", "host", None),
    ("erased", None, "defaults", "no row"),
])
def test_the_manifest_says_where_the_settings_came_from(tmp_path, row, rate, source, why):
    row_file = tmp_path / "board.nvm"
    if row == "stored":
        row_file.write_bytes(nvm.encode_row({"IMU_ODR_HZ": 200}))
    argv = script("razor-log") + ["--scenario", "stationary", "--seconds", "1", "--speed", "max",
                                  "--out", str(tmp_path / "run"), "--nvm", str(row_file)]
    if rate:
        argv += ["--rate", rate]
    result = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    manifest = read_manifest(tmp_path / "run.json")
    settings = manifest["settings"]
    assert (settings["source"], settings["why"]) == (source, why)
    assert settings["set_by_logger"] == (["IMU_ODR_HZ"] if rate else [])
    assert params.settings_said(settings["board"])["from"] == ("defaults" if row == "erased" else "flash")
    assert manifest["params"]["IMU_ODR_HZ"] == float(rate or (200 if row == "stored" else 100))
    assert manifest["source"]["nvm"] == str(row_file)
