"""numba's ``njit``, deferred to a kernel's first call, for the modules every program imports
(the tlog's and the codec's kernels, the screen of impossible samples, the loss accounting, the
sensor model, the Allan deviation).

Importing numba takes a quarter of a second. With these kernels a program that ends before it runs
one (its ``--help``, the one line for a bad argument or a missing file) never imports it. On the
first call of a kernel, every kernel of its module becomes a numba dispatcher at once, under a
lock, and the module's names are bound to the dispatchers. A kernel's calls to its neighbours are
then typed against dispatchers, as plain ``numba.njit`` would type them, and ``prange`` becomes
numba's. The options are numba's own, and so is the on-disk cache: a dispatcher made later from
the same function finds the same entries. The filters' modules use numba directly (they are
imported only by the programs that run a filter, and use its extension API).
"""

from __future__ import annotations

import functools
import threading

_made = threading.Lock()

prange = range  # what a kernel's loop calls until its module's kernels are made: numba's prange then


class Kernel:
    """A function that ``njit(**options)`` makes a numba dispatcher of on its first call (with the
    rest of its module's kernels); until then, only the function. Calls go to the dispatcher."""

    def __init__(self, py_func, options: dict):
        self.py_func, self.options, self.dispatcher = py_func, options, None
        functools.update_wrapper(self, py_func)

    def __call__(self, *args):
        dispatcher = self.dispatcher
        if dispatcher is None:
            dispatcher = made(self)
        return dispatcher(*args)

    def __repr__(self) -> str:
        return f"<kernel {self.__module__}.{self.__qualname__} ({'made' if self.dispatcher else 'not made yet'})>"


def njit(*function, **options):
    """``numba.njit``'s decorator (with or without options), the dispatcher made on first call."""
    if function:
        return Kernel(function[0], options)
    return lambda py_func: Kernel(py_func, options)


def made(kernel: Kernel):
    """kernel's dispatcher, and every other kernel's of its module (numba imported now)."""
    with _made:
        if kernel.dispatcher is None:
            import numba

            names = kernel.py_func.__globals__
            if names.get("prange") is prange:  # (first: a kernel another thread calls now must see numba's)
                names["prange"] = numba.prange
            for name, value in list(names.items()):
                if isinstance(value, Kernel) and value.dispatcher is None:
                    value.dispatcher = numba.njit(**value.options)(value.py_func)
                    names[name] = value.dispatcher
    return kernel.dispatcher
