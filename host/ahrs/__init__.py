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
        for keys_too in (True, False):  # a file with a wrong key still shows whose it is by its sections

            def fits(schema):
                return all(section in schema and not (keys_too and isinstance(keys, dict)
                                                      and not set(keys) <= set(schema[section]))
                           for section, keys in doc.items())

            matching = [n for n, module in FILTERS.items() if fits(module.Settings.SCHEMA)]
            if len(matching) == 1:
                return matching[0]
    return DEFAULT_FILTER
