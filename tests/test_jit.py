"""protocol.jit: numba's njit deferred to a kernel's first call (the modules every program imports
load without numba; a program that ends before its first kernel never imports it)."""

import subprocess
import sys
import textwrap

from helpers import REPO


def run_python(code: str, cwd=REPO) -> str:
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=cwd, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_the_programs_and_the_kernels_modules_import_without_numba():
    out = run_python("""
        import sys
        import protocol, protocol.recording, protocol.screen, protocol.tlog
        import host.acquire.accounting, host.noise.allan, firmware_emu.sensor_model
        import host.cli.log, host.cli.noise, firmware_emu.cli
        print("numba" in sys.modules)
        """)
    assert out.split() == ["False"]


KERNELS = '''
import numpy as np
from protocol.jit import njit, prange


@njit(cache=False, inline="always")
def square(x):
    return x * x


@njit(cache=False, parallel=True)
def sum_of_squares(a):
    total = 0.0
    for i in prange(a.size):
        total += square(a[i])
    return total


@njit
def twice(x):
    return 2 * x
'''


def test_the_first_call_makes_every_kernel_of_its_module_with_numbas_prange(tmp_path):
    (tmp_path / "kernels_here.py").write_text(KERNELS)
    out = run_python(f"""
        import sys, threading
        sys.path.insert(0, {str(tmp_path)!r})
        import numpy as np
        import kernels_here as k
        from kernels_here import twice  # a name bound before the kernels are made: it still calls them
        from protocol.jit import Kernel
        print("numba" in sys.modules, isinstance(k.square, Kernel), k.prange is range)
        a = np.arange(1000.0)
        results = []
        threads = [threading.Thread(target=lambda: results.append(k.sum_of_squares(a))) for _ in range(2)]
        for t in threads: t.start()
        for t in threads: t.join()
        import numba
        from numba.core.registry import CPUDispatcher
        print(results == [float((a * a).sum())] * 2, twice(21), k.prange is numba.prange,
              all(isinstance(getattr(k, n), CPUDispatcher) for n in ("square", "sum_of_squares", "twice")),
              k.sum_of_squares.py_func.__name__, twice.dispatcher is k.twice)
        """)
    assert out.split() == ["False", "True", "True", "True", "42", "True", "True", "sum_of_squares", "True"]
