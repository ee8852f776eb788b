"""The host side: serial link, device session, logger, noise analysis, AHRS, tuning, viewer, CLIs."""
