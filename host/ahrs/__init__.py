"""Attitude and heading estimation: quaternion utilities, measurement models, filters, metrics.

``FILTERS`` holds every filter (a ``host.ahrs.filter.Filter``: settings, compiled step, counters;
its batch run, per-sample filter and tuning kernel built from them), which razor-ahrs, razor-tune,
razor-view and razor-log --view select with ``--filter NAME`` (``filter_named``).
"""

from __future__ import annotations

from host.ahrs.settings import read_toml

DEFAULT_FILTER = "mekf"  # docs/filters.md compares the two
FILTER_NAMES = ("mekf", "thesis")  # FILTERS' names, sorted (--filter's choices): known without loading a filter
FILTER_HELP = ("the attitude filter: mekf (a disturbance-robust multiplicative EKF) or thesis (the thesis's "
               "EKF); default mekf, or the filter whose settings the parameter file holds")  # every --filter


def __getattr__(name: str):
    """``FILTERS`` made on first use: importing a part of host.ahrs (its site or settings, as
    razor-noise does) does not load both filters' modules and their compiled kernels."""
    if name == "FILTERS":
        from host.ahrs.mekf import MEKF
        from host.ahrs.thesis_ekf import THESIS_EKF

        globals()["FILTERS"] = filters = {"thesis": THESIS_EKF, "mekf": MEKF}
        assert tuple(sorted(filters)) == FILTER_NAMES
        return filters
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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
        schemas = {n: f.Settings.SCHEMA for n, f in __getattr__("FILTERS").items()}
        by_sections = [n for n, sc in schemas.items() if all(section in sc for section in doc)]
        by_keys = [n for n in by_sections if all(not isinstance(keys, dict) or set(keys) <= set(schemas[n][section])
                                                  for section, keys in doc.items())]
        for matching in (by_keys, by_sections):  # a file with a wrong key still shows whose it is by its sections
            if len(matching) == 1:
                return matching[0]
    return DEFAULT_FILTER
