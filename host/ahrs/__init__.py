"""Attitude and heading estimation: quaternion utilities, measurement models, filters, metrics.

``FILTERS`` names each filter's module; every one offers the same entry points (``Settings``,
``read_settings``, ``prepare_for``, ``run``, ``kernel_sums``, ``evaluate``, ``compile_seconds``,
``updates_line`` (its counters in a line), and ``Online(settings).step`` for one sample at a time,
an ``estimate.OnlineFilter``), with the status bits of ``estimate.STATUS``, which
razor-ahrs, razor-tune, razor-view and razor-log --view select with ``--filter NAME``
(``filter_named``: the MEKF unless a parameter file is the thesis EKF's).
"""

from __future__ import annotations

from host.ahrs import mekf, thesis_ekf
from host.ahrs.settings import read_toml

FILTERS = {"thesis": thesis_ekf, "mekf": mekf}
DEFAULT_FILTER = "mekf"  # below VQF on BROAD's trials and below the thesis EKF under a car's accelerations


def filter_named(name: str | None, params_path: str | None = None) -> str:
    """The filter a program runs: the one named (``--filter``), else the one whose settings the
    parameter file holds (its sections and keys fit one filter's schema only: the thesis EKF's
    [measurement] or [gyro_bias] gm_tau_s, the MEKF's [accelerometer], [rest] or [sensor]
    gyro_noise_deg_s_rt_hz), else DEFAULT_FILTER. A file that cannot be read raises SettingsError
    (one line)."""
    if name is not None:
        return name
    if params_path:
        doc = read_toml(params_path)
        schemas = {n: module.Settings.SCHEMA for n, module in FILTERS.items()}
        by_sections = [n for n, sc in schemas.items() if all(section in sc for section in doc)]
        by_keys = [n for n in by_sections if all(not isinstance(keys, dict) or set(keys) <= set(schemas[n][section])
                                                  for section, keys in doc.items())]
        for matching in (by_keys, by_sections):  # a file with a wrong key still shows whose it is by its sections
            if len(matching) == 1:
                return matching[0]
    return DEFAULT_FILTER
