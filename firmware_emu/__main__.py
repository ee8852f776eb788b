"""``python -m firmware_emu ...`` is ``razor-emu ...`` (how the host starts it as a child process)."""

from firmware_emu.cli import emu_main

raise SystemExit(emu_main())
