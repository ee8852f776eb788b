"""``python -m firmware_emu ...`` is ``razor-emu ...`` (how the host starts it as a child process)."""

from firmware_emu.cli import emu_main
from protocol.programs import end_now

code = emu_main()
# Everything is written by now (the port closed, --stats and --nvm on disk, the last line said):
# the interpreter's teardown would take most of a second more, which a host waiting for its
# emulator to end (razor-log) would wait through.
end_now(code if isinstance(code, int) else 1)
