"""Attitude and heading estimation: quaternion utilities, measurement models, filters, metrics.

``FILTERS`` names each filter's module; every one offers the same entry points (``Settings``,
``read_settings``, ``prepare_for``, ``run``, ``kernel_sums``, ``evaluate``, ``compile_seconds``,
``updates_line`` (its counters in a line), and ``Online(settings).step`` for one sample at a time,
an ``estimate.OnlineFilter``), with the status bits of ``estimate.STATUS``, which
razor-ahrs, razor-tune and razor-view select with ``--filter NAME``.
"""

from host.ahrs import mekf, thesis_ekf

FILTERS = {"thesis": thesis_ekf, "mekf": mekf}
