"""``python -m firmware_emu ...`` is ``razor-emu ...`` (how the host starts it as a child process)."""

import os
import sys

from firmware_emu.cli import emu_main

code = emu_main()
# Everything is written by now (the port closed, --stats and --nvm on disk, the last line said):
# the interpreter's teardown (numba's and LLVM's modules) would take most of a second more, which
# a host waiting for its emulator to end (razor-log) would wait through.
sys.stdout.flush()
sys.stderr.flush()
os._exit(code if isinstance(code, int) else 1)
