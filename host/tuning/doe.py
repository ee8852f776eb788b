"""Two-level screening of the nine noise parameters (the thesis's design of experiments, section 4.1).

Designs (pyDOE3): by default the 32-run resolution-IV fractional factorial of nine factors (main
effects free of two-factor interactions), or the full 2^9 = 512-run factorial. Levels are
multiplicative around the nominal point, value = nominal * factor^coded with coded = -1 or +1 (the
parameters are positive scales). The main effect of a factor is, as the thesis defines it, the mean
error at +1 minus the mean error at -1. Which effects stand out from noise is judged by Lenth's
pseudo standard error (Lenth 1989, Technometrics 31:469), the usual test for unreplicated two-level
designs: margin of error ME = t(0.975, m/3) * PSE over the m effects.

Over several recordings the same runs also give each recording's own main effects (of its ln
error, the same as of its ratio to the nominal point; for ``nis``, of the likelihood itself), and
for every factor the number of recordings whose effect has the sign of the overall one. An effect
that the recordings do not share is one a tuning on them will not carry to the next recording
(``benchmarks/tune_agreement.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from host.ahrs.settings import TUNABLE
from host.tuning.space import TuningError
from protocol.files import save_figure

DESIGNS = ("fractional", "full")
DEFAULT_FACTOR = 2.0


def design(kind: str = "fractional", n_factors: int = len(TUNABLE)) -> np.ndarray:
    """Coded design (runs, n_factors) of -1 and +1."""
    from pyDOE3 import ff2n, fracfact_by_res  # here, not at import: razor-tune's start goes without them

    if kind == "fractional":
        return fracfact_by_res(n_factors, 4).astype(np.float64)
    if kind == "full":
        return ff2n(n_factors).astype(np.float64)
    raise TuningError(f"unknown design {kind!r}; choose one of {', '.join(DESIGNS)}")


def main_effects(coded: np.ndarray, response: np.ndarray) -> np.ndarray:
    """Mean response at +1 minus mean response at -1, per factor."""
    return np.array([response[coded[:, j] > 0].mean() - response[coded[:, j] < 0].mean()
                     for j in range(coded.shape[1])])


def lenth(effects: np.ndarray, confidence: float = 0.95) -> tuple[float, float]:
    """Lenth's pseudo standard error and margin of error of unreplicated effects."""
    from scipy.stats import t as student_t  # (see design)

    a = np.abs(np.asarray(effects, dtype=np.float64))
    s0 = 1.5 * np.median(a)
    trimmed = a[a < 2.5 * s0]
    pse = 1.5 * float(np.median(trimmed)) if trimmed.size else float(s0)
    me = float(student_t.ppf(0.5 + confidence / 2, a.size / 3.0)) * pse
    return pse, me


def sharing_sign(per_recording: np.ndarray, overall: np.ndarray) -> np.ndarray:
    """(n,) per factor: how many rows of per_recording (recordings, n) have the sign of overall (n,)
    (an effect of exactly 0 has no sign and shares none)."""
    return (np.sign(per_recording) * np.sign(overall) > 0).sum(axis=0)


@dataclass(frozen=True)
class Screening:
    """kind; factor (level ratio); names of the factors; coded (runs, n); thetas (runs, n) SI; response (runs,) fitness;
    effects (n,) main effects in the fitness's unit; pse, margin (Lenth); significant (n,) bool;
    recording_effects (recordings, n): each recording's own main effects, of its ln error (for
    ``nis``, of its NLL per update), or None (a fitness without recordings)."""

    kind: str
    factor: float
    names: tuple
    coded: np.ndarray
    thetas: np.ndarray
    response: np.ndarray
    effects: np.ndarray
    pse: float
    margin: float
    significant: np.ndarray
    recording_effects: np.ndarray | None = None
    recording_unit: str = "ln error"

    @property
    def agreeing(self) -> np.ndarray | None:
        """(n,) per factor: how many recordings' own effects have the overall effect's sign."""
        if self.recording_effects is None:
            return None
        return sharing_sign(self.recording_effects, self.effects)

    def as_dict(self) -> dict:
        order = np.argsort(-np.abs(self.effects))
        out = {"design": self.kind, "runs": int(self.coded.shape[0]), "level_factor": self.factor,
               "effects": {self.names[i]: float(self.effects[i]) for i in order},
               "lenth_pse": self.pse, "margin_of_error": self.margin,
               "significant": [self.names[i] for i in order if self.significant[i]]}
        if self.recording_effects is not None:
            agreeing = self.agreeing
            out["recordings"] = int(self.recording_effects.shape[0])
            out["agreeing_recordings"] = {self.names[i]: int(agreeing[i]) for i in order}
            out["recording_effects_unit"] = self.recording_unit
            out["recording_effects"] = {self.names[i]: [float(x) for x in self.recording_effects[:, i]]
                                        for i in order}
        return out


def screen(fitness, nominal, kind: str = "fractional", factor: float = DEFAULT_FACTOR,
           names: tuple | None = None) -> Screening:
    """Run the design through ``fitness`` (a callable on (K, n) SI arrays) around ``nominal``; the
    factors' names default to those of the fitness's settings (``Fitness.settings.TUNABLE``)."""
    if not factor > 1:
        raise TuningError(f"the DoE level factor must be more than 1, not {factor:g}")
    if names is None:
        names = tuple(t.name for t in getattr(getattr(fitness, "settings", None), "TUNABLE", TUNABLE))
    coded = design(kind, len(names))
    thetas = np.asarray(nominal, dtype=np.float64) * factor ** coded
    recording_effects, unit = None, "ln error"
    if hasattr(fitness, "per"):  # a Fitness: the same runs, recording by recording
        per = fitness.per(thetas)
        response = np.asarray(fitness.aggregate(per), dtype=np.float64)
        # the effect of ln(f / f_nominal) is that of ln f: the nominal point's constant cancels
        if fitness.objective == "nis":
            own, unit = per, "NLL per update"
        else:
            own = np.log(np.maximum(per, 1e-12))
        recording_effects = np.array([main_effects(coded, r) for r in own])
    else:
        response = np.asarray(fitness(thetas), dtype=np.float64)
    effects = main_effects(coded, response)
    pse, margin = lenth(effects)
    return Screening(kind, float(factor), tuple(names), coded, thetas, response, effects, pse, margin,
                     np.abs(effects) > margin, recording_effects, unit)


def pareto_chart(s: Screening, path: str, unit: str = "deg") -> None:
    """Bars of |main effect| in descending order (colour: sign), with Lenth's margin of error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    order = np.argsort(-np.abs(s.effects))
    names = [s.names[i] for i in order]
    values = np.abs(s.effects[order])
    colors = ["C3" if s.effects[i] > 0 else "C0" for i in order]
    fig, ax = plt.subplots(figsize=(10, 4.8), layout="constrained")
    ax.bar(range(len(names)), values, color=colors)
    several = s.recording_effects is not None and s.recording_effects.shape[0] > 1
    if several:  # how many recordings share each effect's sign: under its name, clear of the bars and lines
        agreeing = s.agreeing
        names = [f"{name} ({agreeing[i]}/{s.recording_effects.shape[0]})" for name, i in zip(names, order)]
    # the margin is an effect size, read on the left axis: its own style, and headroom above it so that
    # it does not sit on the right axis's 100 %
    margin = ax.axhline(s.margin, color="C2", ls="-.", lw=1.5,
                        label=f"Lenth margin of error (left axis): {s.margin:.3g}")
    ax.annotate(f"{s.margin:.3g}", (0, s.margin), xycoords=("axes fraction", "data"), xytext=(3, 3),
                textcoords="offset points", color="C2", fontsize=8)
    ax.set_ylim(0, 1.3 * max(s.margin, values.max()) or 1.0)
    share = ax.twinx()
    total = values.sum() if values.sum() > 0 else 1.0
    cumulative, = share.plot(range(len(names)), 100 * np.cumsum(values) / total, "k.-", lw=0.8,
                             label="cumulative share of |effects| (right axis)")
    share.set_ylim(0, 105)
    share.set_ylabel("cumulative share of |effects| (%)")
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels(names, rotation=40, ha="right", fontsize=8)
    ax.set_ylabel(f"|main effect| ({unit})")
    ax.set_title(f"DoE screening, {s.kind} design, {s.coded.shape[0]} runs, levels nominal x/÷ {s.factor:g}"
                 + (" (k/n: recordings sharing the effect's sign)" if several else ""), fontsize=9)
    signs = [Patch(color="C3", label="error grows with the parameter"),
             Patch(color="C0", label="error falls as the parameter grows")]
    fig.legend(handles=signs + [margin, cumulative], fontsize=8, loc="outside right upper")
    save_figure(fig, path)
    plt.close(fig)
