"""Build and run the libFuzzer target of the firmware core's input path (fuzz_receive.c).

    python firmware/fuzz/build.py [--out DIR] [--seconds S]

builds DIR/fuzz_receive (the core, the generated MAVLink headers and tables, the stub board) with
clang -fsanitize=fuzzer,address,undefined, writes a seed corpus of host messages into DIR/seeds
(pymavlink), and with --seconds S runs it for S seconds on one process over DIR/corpus (found
inputs are kept there, a crash is written to DIR/crash-*). The exit status is libFuzzer's: 0 when
nothing was found. docs/firmware.md, "Fuzzing the input path", has the commands and the results.
"""

import argparse
import glob
import os
import shutil
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
CORE = os.path.join(REPO, "firmware", "core")
# the host build's warnings (setup.py), under clang
FLAGS = ["-std=c11", "-g", "-O1", "-Wall", "-Wextra", "-Werror", "-Wpedantic", "-Wshadow", "-Wundef",
         "-Wno-address-of-packed-member", "-fno-sanitize-recover=all",
         "-fsanitize=fuzzer,address,undefined"]


class FuzzBuildError(Exception):
    """The target could not be built (the message says why)."""


def clang() -> str | None:
    return shutil.which(os.environ.get("RAZOR_CLANG", "clang"))


def build(out: str) -> str:
    """Compile the target into out; its path."""
    sys.path.insert(0, REPO)
    from protocol import firmware_tables

    cc = clang()
    if cc is None:
        raise FuzzBuildError("clang is not installed (apt-get install clang)")
    generated = os.path.join(out, "generated")
    sources = (sorted(glob.glob(os.path.join(CORE, "*.c"))) + firmware_tables.generate(generated)
               + [os.path.join(HERE, "fuzz_receive.c")])
    target = os.path.join(out, "fuzz_receive")
    result = subprocess.run([cc, *FLAGS, f"-I{CORE}", f"-I{generated}", *sources, "-lm", "-o", target],
                            capture_output=True, text=True)
    if result.returncode != 0:
        raise FuzzBuildError(f"clang failed: {result.stderr.strip()}")
    return target


# fuzz_receive.c's MSGIDS, in its order: a record's sel picks one of them
MSGIDS = (23, 20, 21, 76, 75, 111, 0, 66)


def sessions():
    """(name, messages): what hosts send a board, as seeds."""
    from pymavlink.dialects.v20 import common as mavlink

    sys.path.insert(0, REPO)
    from protocol import params

    def command(cmd, p1=0.0, p2=0.0):
        return mavlink.MAVLink_command_long_message(1, 200, cmd, 0, p1, p2, 0, 0, 0, 0, 0)

    param_sets = [mavlink.MAVLink_param_set_message(1, 200, p.name.encode(), p.default, p.type)
                  for p in params.PARAMS]
    yield "params", [mavlink.MAVLink_param_request_list_message(1, 200),
                     mavlink.MAVLink_param_request_read_message(1, 200, b"IMU_ODR_HZ", -1),
                     mavlink.MAVLink_param_request_read_message(1, 200, b"", 3), *param_sets]
    yield "stream", [command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 105, 0),
                     command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 105),
                     mavlink.MAVLink_command_int_message(1, 200, 0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                                         0, 0, 105, 10000, 0, 0, 0, 0, 0),
                     command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148), command(mavlink.MAV_CMD_REQUEST_MESSAGE, 253),
                     mavlink.MAVLink_timesync_message(0, 42),
                     mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3),
                     mavlink.MAVLink_request_data_stream_message(1, 200, 0, 10, 1)]
    yield "storage", [mavlink.MAVLink_param_set_message(1, 200, b"IMU_GYRO_FSR", 250, 4),
                      command(mavlink.MAV_CMD_PREFLIGHT_STORAGE, 1), command(mavlink.MAV_CMD_PREFLIGHT_STORAGE, 0),
                      command(mavlink.MAV_CMD_PREFLIGHT_STORAGE, 2),
                      command(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1),
                      command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 105, 0)]


def seeds(folder: str) -> None:
    """The sessions in both kinds of input (fuzz_receive.c): raw bytes, and framed records."""
    from pymavlink.dialects.v20 import common as mavlink

    os.makedirs(folder, exist_ok=True)
    for name, messages in sessions():
        mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        frames = [m.pack(mav) for m in messages]
        framed = bytearray([1])
        for m, frame in zip(messages, frames):
            payload = frame[10:-2]  # MAVLink 2: the magic and 9 header bytes, then the CRC
            framed += bytes([MSGIDS.index(m.id), len(payload)]) + payload
        for kind, data in (("raw", b"\0" + b"".join(frames)), ("framed", bytes(framed))):
            with open(os.path.join(folder, f"{kind}-{name}"), "wb") as f:
                f.write(data)


def run(target: str, folder: str, seconds: int) -> int:
    """libFuzzer's exit status: 0 when nothing was found in the time."""
    corpus = os.path.join(folder, "corpus")
    os.makedirs(corpus, exist_ok=True)
    argv = [target, f"-max_total_time={seconds}", "-print_final_stats=1", "-timeout=10",
            f"-artifact_prefix={folder}/", "-max_len=4096", corpus, os.path.join(folder, "seeds")]
    return subprocess.run(argv).returncode


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=os.path.join(REPO, "build", "fuzz"), help="build folder (default build/fuzz)")
    ap.add_argument("--seconds", type=int, default=0, help="run the fuzzer this long after building")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    try:
        target = build(args.out)
    except FuzzBuildError as exc:
        print(f"fuzz: {exc}", file=sys.stderr)
        return 2
    seeds(os.path.join(args.out, "seeds"))
    print(target)
    return run(target, args.out, args.seconds) if args.seconds else 0


if __name__ == "__main__":
    sys.exit(main())
