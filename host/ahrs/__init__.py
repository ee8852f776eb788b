"""Attitude and heading estimation: quaternion utilities, measurement models, filters, metrics.

``FILTERS`` names each filter's module; every one offers the same entry points (``Settings``,
``read_settings``, ``prepare_for``, ``run``, ``kernel_sums``, ``evaluate``, ``compile_seconds``), which
razor-ahrs, razor-tune and razor-view select with ``--filter NAME``.
"""

from host.ahrs import thesis_ekf

FILTERS = {"thesis": thesis_ekf}
