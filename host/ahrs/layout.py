"""A filter's flat arrays by name: its coefficients, state slots and counters, each declared once.

The compiled code indexes flat float64 arrays (fast in numba, and shared by the batch run, the
parallel kernel and the per-sample filter); a declaration here gives every slot its name and
offset, as a named tuple of integers that numba reads as constants (``AUX.t_last``), so that no
index is written or kept in step by hand.
"""

from __future__ import annotations

from collections import namedtuple
from dataclasses import dataclass
from typing import Callable

import numpy as np


class Slots:
    """Named runs of a flat array, from a table of one slot a line: its name, ``[n]`` after it
    for a vector of n, and what it holds::

        Slots("Aux", '''
            t_last      the last sample's time
            gyro[3]     the last gyro sample
        ''')

    ``at`` is the named tuple of offsets (a vector's first slot), ``size`` the array's length,
    ``names`` and ``lengths`` the slots' in order."""

    def __init__(self, typename: str, table: str):
        self.names, self.lengths, offsets, at = (), (), [], 0
        for line in filter(str.strip, table.splitlines()):
            word = line.split()[0]
            name, _, rest = word.partition("[")
            length = int(rest.rstrip("]")) if rest else 1
            self.names += (name,)
            self.lengths += (length,)
            offsets.append(at)
            at += length
        self.at = namedtuple(typename, self.names)(*offsets)
        self.size = at


def counters(typename: str, *names: str) -> Slots:
    """A filter's counters: one int64 slot each, in the order razor-ahrs reports them."""
    return Slots(typename, "\n".join(names))


def _same(v):
    return v


@dataclass(frozen=True)
class Coef:
    """A coefficient: ``derive`` of the settings' ``field`` (a scalar or a 3-vector), into
    ``length`` slots. For a tunable field ``derive`` must work element-wise on arrays too (the
    population kernel derives a column of parameter sets at once)."""

    name: str
    field: str
    length: int = 1
    derive: Callable = _same


class Coefficients(Slots):
    """A filter's coefficients: derived from its settings once, read-only in the compiled step."""

    def __init__(self, typename: str, *coefs: Coef):
        super().__init__(typename, "\n".join(f"{c.name}[{c.length}]" for c in coefs))
        self.coefs = coefs

    def of(self, settings) -> np.ndarray:
        """The coefficient vector of one settings object."""
        out = np.empty(self.size)
        for c, at in zip(self.coefs, self.at):
            out[at:at + c.length] = np.asarray(c.derive(getattr(settings, c.field)), dtype=np.float64)
        return out

    def population(self, settings, thetas: np.ndarray) -> np.ndarray:
        """(K, size) coefficients: the settings' with each row of thetas (K, tunables: SI, in
        ``settings.TUNABLE`` order) in place of the tunable values."""
        out = np.tile(self.of(settings), (thetas.shape[0], 1))
        for j, t in enumerate(settings.TUNABLE):
            for c, at in zip(self.coefs, self.at):
                if c.field == t.field:
                    out[:, at + (t.axis or 0)] = c.derive(thetas[:, j])
        return out
