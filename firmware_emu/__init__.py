"""The device side: the emulated Razor M0 firmware, its pty transport, sample sources and faults."""
