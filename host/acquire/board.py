"""Finding the Razor M0 on USB by its VID:PID, and again by its serial number after a replug."""

from __future__ import annotations

import serial.tools.list_ports

from protocol import RazorError
from protocol.device import BOOTLOADER_PID, RAZOR_PID, RAZOR_VID


def find_razor() -> tuple[str, str | None]:
    """The port of the Razor on USB (VID:PID 1B4F:9D0F) and its serial number."""
    ports = list(serial.tools.list_ports.comports())
    boards = [p for p in ports if (p.vid, p.pid) == (RAZOR_VID, RAZOR_PID)]
    if boards:
        return boards[0].device, boards[0].serial_number
    loader = [p for p in ports if (p.vid, p.pid) == (RAZOR_VID, BOOTLOADER_PID)]
    if loader:
        raise RazorError(f"a Razor is in its bootloader on {loader[0].device} (1B4F:9D0E): "
                         "press reset once (or flash the firmware), then try again")
    raise RazorError("no Razor found on USB (1B4F:9D0F); connect one, give --port PORT, "
                     "or try --scenario stationary")


def resolver(serial_number: str | None):
    """Re-find the board by its USB serial number after a replug (its port name may change)."""
    def resolve():
        for p in serial.tools.list_ports.comports():
            if (p.vid, p.pid) == (RAZOR_VID, RAZOR_PID) and (serial_number is None
                                                              or p.serial_number == serial_number):
                return p.device
        return None
    return resolve
