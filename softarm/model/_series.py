"""Power-series coefficients of the PCC shape functions and of the xi-integrals of the dynamics.

Every quantity of the one-section model is an entire function of the squared bending angle
``x = phi^2 = u^2 + v^2`` (docs/model.md §1–2), so we never divide by phi. The shape functions

    f1(xi) = (1 - cos(xi phi)) / phi^2 = sum_k (-1)^k xi^(2k+2) x^k / (2k+2)!
    f2(xi) =  sin(xi phi) / phi        = sum_k (-1)^k xi^(2k+1) x^k / (2k+1)!
    f3(xi) = (xi phi - sin(xi phi)) / phi^3 = sum_k (-1)^k xi^(2k+3) x^k / (2k+3)!

have, term by term, one power of xi per power of x. Products of them therefore integrate over
xi in [0, 1] *exactly*, term by term, into power series in x: the inertia and gravity
integrals below are the exact xi-integrals (not a quadrature), truncated where the terms fall
under float64 resolution for phi < 2 pi. Coefficients are derived in exact rational
arithmetic (`_dynamics_table`, `_kinematics_table`, `_moment_table`) and shipped as their
float64 values in `softarm.model._series_tables` (deriving them cost every process ~0.05 s of
CPU at import). After changing a derivation: ``python -m softarm.model._series`` rewrites the
tables (tests/test_series.py fails until then), then clear numba's caches
(``find softarm -name '*.nb*' -delete``): the kernels embed the tables as constants and their
caches key on their own files only.
"""

from __future__ import annotations

from fractions import Fraction
from math import factorial

import numpy as np

#: terms kept in the series of single shape functions (kinematics): truncation < 1e-22 for
#: phi <= 2 pi
N_KIN = 24
#: terms kept in the series of the inertia integrals (products of two shape functions grow
#: like (4x)^k / (2k)!): truncation < 1e-20 relative for phi <= 2 pi
N_DYN = 36
_NBUILD = N_DYN + 4


class _S:
    """A series sum_k c[k] x^k xi^(2k + e) (exact rationals)."""

    def __init__(self, c, e):
        self.c = list(c) + [Fraction(0)] * (_NBUILD - len(c))
        self.e = e

    def __mul__(self, other):
        if isinstance(other, (int, Fraction)):
            return _S([other * a for a in self.c], self.e)
        c = [sum((self.c[j] * other.c[n - j] for j in range(n + 1)), Fraction(0))
             for n in range(_NBUILD)]
        return _S(c, self.e + other.e)

    __rmul__ = __mul__

    def __add__(self, other):
        if other.e != self.e:
            raise AssertionError("inhomogeneous xi powers")  # a derivation error, not input
        return _S([a + b for a, b in zip(self.c, other.c)], self.e)

    def times_x(self):
        # x^(k+1) xi^(2k+e) = x^j xi^(2j + e - 2)
        return _S([Fraction(0)] + self.c[:-1], self.e - 2)

    def times_xi(self):
        return _S(self.c, self.e + 1)

    def d_dx(self):
        # d/dx of x^k xi^(2k+e) = k x^(k-1) xi^(2(k-1) + e + 2)
        return _S([(k + 1) * self.c[k + 1] for k in range(_NBUILD - 1)], self.e + 2)

    def integral(self, n):
        """Coefficients of int_0^1 (.) dxi as a power series in x, first n terms."""
        return [float(self.c[k] / (2 * k + self.e + 1)) for k in range(n)]


def _shape(offset):
    return _S([Fraction((-1) ** k, factorial(2 * k + offset)) for k in range(_NBUILD)], offset)


f1, f2, f3 = _shape(2), _shape(1), _shape(3)
f1x, f2x = f1.d_dx(), f2.d_dx()


def _d(coeffs):
    return [(k + 1) * coeffs[k + 1] for k in range(len(coeffs) - 1)] + [0.0]


def _dynamics_table():
    """(N_DYN, 14) coefficients: A1, A2, A3, A4, B1, F1, F2 and their x-derivatives.

    With s the arc length and rho = (u, v) (see dynamics.py):
        A1 = int f1^2,  A2 = 4 int (f1 f1' + x f1'^2 + f2'^2),
        A3 = int (f1^2 + 2 x f1 f1' + 2 f2 f2'),  A4 = int (x f1^2 + f2^2),
        B1 = int (x f3^2 - 2 xi f3),  F1 = int f1,  F2 = int f2   (' = d/dx, int over xi).
    """
    a1 = f1 * f1
    a2 = 4 * (f1 * f1x + (f1x * f1x).times_x() + f2x * f2x)
    a3 = f1 * f1 + 2 * (f1 * f1x).times_x() + 2 * (f2 * f2x)
    a4 = (f1 * f1).times_x() + f2 * f2
    b1 = (f3 * f3).times_x() + (-2) * f3.times_xi()
    base = [s.integral(N_DYN + 1) for s in (a1, a2, a3, a4, b1, f1, f2)]
    cols = [b[:N_DYN] for b in base] + [_d(b)[:N_DYN] for b in base]
    return np.ascontiguousarray(np.array(cols).T)


def _kinematics_table():
    """(N_KIN, 8) coefficients in y of F1, F2, F3, F1', F2', F3', F1'', F2'' (xi = 1)."""
    cols = []
    for s in (f1, f2, f3):
        cols.append([float(c) for c in s.c[:N_KIN + 2]])
    derivs = [_d(c) for c in cols]
    second = [_d(derivs[0]), _d(derivs[1])]
    table = [c[:N_KIN] for c in cols] + [d[:N_KIN] for d in derivs] + [s[:N_KIN] for s in second]
    return np.ascontiguousarray(np.array(table).T)


def _moment_table():
    """(N_DYN, 16) coefficients in x of the multi-section model's moment series
    (softarm.model.multisection_dynamics): F1, F2, F3, F11, F12, F22, G, their x-derivatives,
    and the second x-derivatives of F1, F2 (exact rationals -> float64)."""
    base = [f1, f2, f3, f1 * f1, f1 * f2, f2 * f2,
            f2 * f1x + (-1) * (f1 * f2x)]
    n = N_DYN
    ints = [s.integral(n + 2) for s in base]
    cols = [c[:n] for c in ints] + [_d(c)[:n] for c in ints] \
        + [_d(_d(ints[0]))[:n], _d(_d(ints[1]))[:n]]
    table = np.ascontiguousarray(np.array(cols).T)
    table.setflags(write=False)
    return table


def _shipped(name: str) -> np.ndarray:
    """A table as shipped in `softarm.model._series_tables` (read-only float64).

    The shipped tables are the float64 values of the exact derivation above, written by
    `write_tables` and checked bit for bit against a fresh derivation by tests/test_series.py.
    Without a readable tables module (a merge conflict in it, say) the table is derived here,
    so that the generator still runs.
    """
    try:
        from . import _series_tables
        table = np.array(getattr(_series_tables, name), dtype=np.float64)
    except (ImportError, SyntaxError, AttributeError, ValueError):
        table = {"DYN": _dynamics_table, "KIN": _kinematics_table,
                 "MOM": _moment_table}[name]().copy()
    table.setflags(write=False)
    return table


DYN = _shipped("DYN")
KIN = _shipped("KIN")
#: the moment series of the multi-section model (`_moment_table`)
MOM = _shipped("MOM")


def derived_tables() -> dict[str, np.ndarray]:
    """The tables derived afresh in exact rational arithmetic (what `_shipped` must equal)."""
    return {"DYN": _dynamics_table(), "KIN": _kinematics_table(), "MOM": _moment_table()}


def write_tables(path=None):
    """Write `softarm.model._series_tables` from `derived_tables` (after changing a derivation:
    ``python -m softarm.model._series``). Returns the path written (str or Path, as given;
    default: the module's file in this package)."""
    import os

    path = path or os.path.join(os.path.dirname(os.path.abspath(__file__)), "_series_tables.py")
    lines = ['"""Power-series tables of softarm.model._series, as float64 (generated by',
             '``python -m softarm.model._series`` from the exact rational derivation there; do not',
             'edit: tests/test_series.py checks them bit for bit against a fresh derivation)."""',
             ""]
    for name, table in derived_tables().items():
        lines.append(f"{name} = (")
        for row in table:
            lines.append("    (" + ", ".join(repr(float(v)) for v in row) + "),")
        lines.append(")")
        lines.append("")
    with open(path, "w", encoding="utf-8") as fh:
        fh.write("\n".join(lines))
    return path


#: (x upper bound, terms) for truncating each table at float64 resolution (the terms needed
#: grow with x = phi^2; checked against the full sums in tests/test_dynamics.py)
DYN_CUTS = np.array([[0.5, 10.0], [2.0, 13.0], [9.0, 18.0], [25.0, 23.0], [np.inf, N_DYN]])
KIN_CUTS = np.array([[0.5, 9.0], [2.0, 11.0], [9.0, 15.0], [25.0, 18.0], [np.inf, N_KIN]])


if __name__ == "__main__":   # pragma: no cover - the generator of _series_tables.py
    print(write_tables())
