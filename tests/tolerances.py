"""Shared numerical tolerances for the test-suite (one place, scaled per test)."""

#: float64 rounding, for quantities computed two ways in closed form
EXACT = 1e-12
#: quadrature / series against independent adaptive quadrature
QUADRATURE = 1e-10
#: complex-step derivatives (no subtractive cancellation)
COMPLEX_STEP = 1e-10
#: central finite differences with h ~ 1e-6 (truncation + rounding)
FINITE_DIFF = 1e-6
#: energy drift of the undamped free arm over 2 s with a fine fixed step
ENERGY_DRIFT = 1e-6
