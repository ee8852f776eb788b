"""The emulated board's flash row, kept in a file across emulated power cycles (``razor-emu --nvm``).

The file is the row itself: ``ROW_BYTES`` bytes as the SAMD21's flash holds them (0xFF erased),
read when the board powers on and written whenever its firmware has written the row
(``MAV_CMD_PREFLIGHT_STORAGE``), atomically (a temporary file, fsync, rename), so a kill at any
moment leaves the old row or the new one. ``decode_row`` / ``encode_row`` read and write the layout
the firmware uses (firmware/core/settings.h), for tests and for looking at a file.
"""

from __future__ import annotations

import os
import struct

from protocol import RazorError, params as param_table
from protocol.files import write_atomic

ROW_BYTES = 256  # hal.h HAL_NVM_ROW_BYTES
MAGIC = 0x4D505A52  # settings.h SETTINGS_MAGIC, "RZPM"
HEADER = struct.Struct("<IIIH")  # magic, table digest, stores, count
ERASED = b"\xff" * ROW_BYTES


class NvmError(RazorError):
    """The --nvm file cannot be used (a folder, the wrong size, not writable)."""


def _crc(data: bytes) -> int:
    from pymavlink.generator.mavcrc import x25crc

    return x25crc(data).crc


def encode_row(values: dict | None = None, *, digest: int | None = None, stores: int = 1,
               names: tuple | None = None) -> bytes:
    """A row as the firmware writes it: values by name (the defaults where none), this table's
    digest unless another is given, `names` (default: the table's) in their order."""
    full = param_table.defaults()
    full.update(values or {})
    names = names or tuple(p.name for p in param_table.PARAMS)
    body = HEADER.pack(MAGIC, param_table.table_digest() if digest is None else digest, stores, len(names))
    body += struct.pack(f"<{len(names)}f", *(full.get(n, 0.0) for n in names))
    body += struct.pack("<H", _crc(body))
    return body + b"\xff" * (ROW_BYTES - len(body))


def decode_row(row: bytes) -> dict:
    """What a row holds, as the firmware judges it: ``{"state": "valid" | "no row" | "corrupt" |
    "other table", "stores": int | None, "params": {name: value} | None}``."""
    out = {"state": "corrupt", "stores": None, "params": None}
    if row == ERASED:
        return {**out, "state": "no row"}
    magic, digest, stores, count = HEADER.unpack_from(row)
    used = HEADER.size + 4 * count
    if magic != MAGIC or used + 2 > ROW_BYTES or _crc(row[:used]) != struct.unpack_from("<H", row, used)[0]:
        return out
    if digest != param_table.table_digest() or count != len(param_table.PARAMS):
        return {**out, "state": "other table"}
    values = struct.unpack_from(f"<{count}f", row, HEADER.size)
    named = {p.name: v for p, v in zip(param_table.PARAMS, values)}
    try:
        param_table.validate(named)
    except RazorError:
        return out
    return {"state": "valid", "stores": stores, "params": named}


class NvmFile:
    """The row in a file: checked (and created, erased, where there is none) when opened, so that
    a bad path fails at once and not at the first store."""

    def __init__(self, path: str):
        self.path = os.path.abspath(path)
        shown = f"--nvm {path}"
        if os.path.isdir(self.path):
            raise NvmError(f"{shown}: a folder, not a file")
        if os.path.exists(self.path):
            size = os.path.getsize(self.path)
            if size != ROW_BYTES:
                raise NvmError(f"{shown}: {size} bytes, not a flash row ({ROW_BYTES} bytes, as razor-emu "
                               "writes it); give a new file name to start with an erased row")
            if not os.access(self.path, os.R_OK | os.W_OK):
                raise NvmError(f"{shown}: not readable and writable")
            try:
                with open(self.path, "rb") as f:
                    self.row = f.read()
            except OSError as exc:
                raise NvmError(f"{shown}: cannot read: {exc.strerror or exc}") from None
        else:
            folder = os.path.dirname(self.path)
            if not os.path.isdir(folder):
                raise NvmError(f"{shown}: folder {folder} does not exist")
            self.row = ERASED
        try:  # written now, as it will be (beside it, then renamed): a path that cannot take it fails here
            self.save(self.row)
        except OSError as exc:
            raise NvmError(f"{shown}: cannot write: {exc.strerror or exc}") from None

    def save(self, row: bytes) -> None:
        """Replace the file's row with `row`, atomically."""
        write_atomic(self.path, bytes(row))
        self.row = bytes(row)
