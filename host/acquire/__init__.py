"""Acquisition: the serial link, the device session, sample accounting and the logger."""
