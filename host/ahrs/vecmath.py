"""Elementary functions without branches, for compiled loops that run many filters side by side
(lanes): LLVM vectorises a loop only if its body has no calls it cannot vectorise, and this
llvmlite has no vector math library (no SVML), so libm's atan2, asin, acos and exp each keep a loop
over the lanes scalar. These are written with selects, so that they vectorise; they are within
1-2 ulp of libm and follow IEEE 754 at signed zeros, infinities and NaN (``tests/test_ahrs.py``
checks them against numpy on millions of arguments and every special pair).

``select(c, a, b)`` is ``a if c else b`` as one LLVM select (numba turns a conditional expression
into branches, which a loop then has to predicate, and which numba's inliner copies block by
block).
"""

from __future__ import annotations

import math

from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic


@intrinsic
def select(typingctx, c, a, b):
    """a if c else b, both evaluated, as one select (c a boolean; a, b numbers of one type)."""
    if not isinstance(c, types.Boolean) or a != b or not isinstance(a, types.Number):
        return None

    def codegen(context, builder, signature, args):
        return builder.select(args[0], args[1], args[2])

    return a(c, a, b), codegen


@intrinsic
def _two_to(typingctx, n):
    """2.0 ** n for an integer-valued float n in [-1022, 1023], by its exponent bits."""
    if n != types.float64:
        return None

    def codegen(context, builder, signature, args):
        i64 = ir.IntType(64)
        bits = builder.shl(builder.add(builder.fptosi(args[0], i64), i64(1023)), i64(52))
        return builder.bitcast(bits, ir.DoubleType())

    return types.float64(n), codegen


# atan on [-0.66, 0.66] as x + x z P(z) / Q(z), z = x^2 (Cephes atan.c, S. Moshier; Q monic), and
# the multiples of pi / 4 atan2 adds, each as a double and what it lacks of the true value
_ATAN_P = (-8.750608600031904122785e-1, -1.615753718733365076637e1, -7.500855792314704667340e1,
           -1.228866684490136173410e2, -6.485021904942025371773e1)
_ATAN_Q = (2.485846490142306297962e1, 1.650270098316988542046e2, 4.328810604912902668951e2,
           4.853903996359136964868e2, 1.945506571482613964425e2)
_PI_4 = (0.7853981633974483, 3.061616997868383e-17)
_PI_2 = (1.5707963267948966, 6.123233995736766e-17)
_PI3_4 = (2.356194490192345, 9.184850993605148e-17)
_PI = (3.141592653589793, 1.2246467991473532e-16)


@njit(cache=True, error_model="numpy", inline="always")
def atan2(y, x):
    """math.atan2: Cephes's rational atan of t = min(|x|, |y|) / max(...), or where t > 0.66 of
    (lo - hi) / (lo + hi) (exact: Sterbenz) about pi / 4, moved into the quadrant by selects."""
    ax, ay = abs(x), abs(y)
    swap = ay > ax
    lo = select(swap, ax, ay)
    hi = select(swap, ay, ax)
    both_inf = lo == math.inf
    mid = both_inf | ((lo >= 0.66 * hi) & (hi != 0.0))
    num = select(both_inf, 0.0, select(mid, lo - hi, lo))
    den = select(both_inf | (hi == 0.0), 1.0, select(mid, lo + hi, hi))
    r = num / den
    z = r * r
    p = (((_ATAN_P[0] * z + _ATAN_P[1]) * z + _ATAN_P[2]) * z + _ATAN_P[3]) * z + _ATAN_P[4]
    q = ((((z + _ATAN_Q[0]) * z + _ATAN_Q[1]) * z + _ATAN_Q[2]) * z + _ATAN_Q[3]) * z + _ATAN_Q[4]
    t = r + r * (z * p / q)  # atan(r)
    neg = math.copysign(1.0, x) < 0.0
    # atan2(|y|, x) = base + t or base - t, base a multiple of pi / 4 (0 ... pi)
    base = select(mid, select(neg, _PI3_4[0], _PI_4[0]), select(swap, _PI_2[0], select(neg, _PI[0], 0.0)))
    low = select(mid, select(neg, _PI3_4[1], _PI_4[1]), select(swap, _PI_2[1], select(neg, _PI[1], 0.0)))
    a = math.copysign(base + (low + select(swap == neg, t, -t)), y)
    return select((x == x) & (y == y), a, x + y)


@njit(cache=True, error_model="numpy", inline="always")
def asin(s):
    """math.asin as atan2(s, sqrt(1 - s^2)), 1 - s^2 as (1 - s)(1 + s) (exact where it matters);
    NaN beyond +-1."""
    return atan2(s, math.sqrt((1.0 - s) * (1.0 + s)))


@njit(cache=True, error_model="numpy", inline="always")
def acos(c):
    """math.acos as atan2(sqrt(1 - c^2), c); NaN beyond +-1."""
    return atan2(math.sqrt((1.0 - c) * (1.0 + c)), c)


# exp(r) = 1 + 2 r P(r^2) / (Q(r^2) - r P(r^2)) on |r| <= ln 2 / 2 (Cephes exp.c), ln 2 in two parts
_EXP_P = (1.26177193074810590878e-4, 3.02994407707441961300e-2, 9.99999999999999999910e-1)
_EXP_Q = (3.00198505138664455042e-6, 2.52448340349684104192e-3, 2.27265548208155028766e-1,
          2.00000000000000000009e0)
_LN2 = (6.93145751953125e-1, 1.42860682030941723212e-6)


@njit(cache=True, error_model="numpy", inline="always")
def exp(x):
    """math.exp: x = n ln 2 + r, Cephes's rational exp(r) times 2^n; 0 below -708 (no subnormal
    results), inf above 709.78."""
    xc = select(x > -708.0, select(x < 709.78, x, 709.78), -708.0)
    n = math.floor(xc * 1.4426950408889634 + 0.5)
    r = (xc - n * _LN2[0]) - n * _LN2[1]
    rr = r * r
    p = r * ((_EXP_P[0] * rr + _EXP_P[1]) * rr + _EXP_P[2])
    e = 1.0 + 2.0 * (p / ((((_EXP_Q[0] * rr + _EXP_Q[1]) * rr + _EXP_Q[2]) * rr + _EXP_Q[3]) - p))
    e = e * _two_to(n - 1.0) * 2.0  # (2^1024 is not a double)
    e = select(x > 709.78, math.inf, select(x < -708.0, 0.0, e))
    return select(x == x, e, x)
