"""Excitation programmes: pressure setpoints for identification experiments.

The signal functions (:func:`chirp`, :func:`multisine`, :func:`step_train`) are pure: sampled
times in, gauge pressures [Pa] out. :class:`Programme` bundles one of them with the actuators it
drives, checks it against the regulators' range and samples it for all three actuators.

Defaults suit the paper's arm (the project's model notes: rig and default parameters): with piston area A_eff = 2.6e-4 m^2 and stiffness
K ~ 538 N/m, 100 kPa gives A_eff * p / K ~ 4.8 cm of static elongation, so an offset of 60 kPa
and an amplitude of 50 kPa keep the elongation within ~0.5-5.3 cm (the working stroke is
~0-7 cm), and 0.05-3 Hz over 60 s covers the arm's dominant pole (K / D ~ 4 rad/s) on both
sides. The SMC ITV1031 regulators accept 5-500 kPa.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import scipy.signal

from softarm.twin.actuation import Regulator

__all__ = [
    "P_MIN",
    "P_MAX",
    "KINDS",
    "chirp",
    "multisine",
    "multisine_frequencies",
    "crest_factor",
    "step_train",
    "Programme",
]

#: Regulator range [Pa] of the default :class:`softarm.twin.actuation.Regulator` (SMC ITV1031:
#: 0.005-0.5 MPa gauge).
P_MIN = Regulator().p_min
P_MAX = Regulator().p_max

#: Signal kinds a :class:`Programme` can hold, with the ``params`` each accepts.
KINDS: dict[str, tuple[str, ...]] = {
    "chirp": ("method", "phi"),
    "multisine": ("n_tones", "phases", "spacing", "crest_iterations"),
    "step_train": ("levels", "n_steps", "dwell"),
}


def _positive(name: str, value: float, unit: str) -> float:
    value = float(value)
    if not (value > 0 and math.isfinite(value)):
        raise ValueError(f"{name} must be > 0 {unit} (got {value!r})")
    return value


def _nonnegative(name: str, value: float, unit: str) -> float:
    value = float(value)
    if not (value >= 0 and math.isfinite(value)):
        raise ValueError(f"{name} must be >= 0 {unit} (got {value!r})")
    return value


# --------------------------------------------------------------------------------------------
# signals


def chirp(t: np.ndarray, f0: float = 0.05, f1: float = 3.0, duration: float = 60.0,
          method: str = "linear", offset: float = 60e3, amplitude: float = 50e3,
          phi: float = -90.0) -> np.ndarray:
    """Swept sine ``offset + amplitude * cos(phase(t) + phi)``.

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample times [s].
    f0, f1 : float
        Frequencies [Hz] at ``t = 0`` and ``t = duration``.
    duration : float
        Sweep time ``t1`` [s].
    method : {"linear", "logarithmic"}
        Frequency law, as :func:`scipy.signal.chirp`: ``f(t) = f0 + (f1 - f0) t / t1`` or
        ``f(t) = f0 (f1 / f0)^(t / t1)`` (then ``f0, f1 > 0``); ``phase = 2 pi int_0^t f``.
    offset, amplitude : float
        Mean and amplitude [Pa].
    phi : float
        Phase offset [deg]; the default -90 starts the sweep at the offset, rising, so the
        arm is not kicked by a step at ``t = 0``.

    Returns
    -------
    numpy.ndarray, shape (N,)
        Pressure setpoints [Pa].
    """
    if method not in ("linear", "logarithmic"):
        raise ValueError(f"chirp method must be 'linear' or 'logarithmic' (got {method!r})")
    duration = _positive("duration", duration, "s")
    amplitude = _nonnegative("amplitude", amplitude, "Pa")
    if method == "logarithmic" and not (f0 > 0 and f1 > 0):
        raise ValueError(f"a logarithmic chirp needs f0, f1 > 0 Hz (got {f0!r}, {f1!r})")
    s = scipy.signal.chirp(np.asarray(t, dtype=float), f0=f0, t1=duration, f1=f1,
                           method=method, phi=phi)
    return offset + amplitude * s


def multisine_frequencies(band: Sequence[float], n_tones: int, period: float,
                          spacing: str = "linear") -> np.ndarray:
    """Tones of a periodic multisine: ``n_tones`` harmonics of ``1 / period`` in ``band``.

    Parameters
    ----------
    band : (float, float)
        Lowest and highest tone [Hz].
    n_tones : int
        Number of tones.
    period : float
        Period of the multisine [s]; tones are integer multiples of ``1 / period``, so a
        record of whole periods has no spectral leakage.
    spacing : {"linear", "log"}
        Spread of the tones over the band.

    Returns
    -------
    numpy.ndarray, shape (n_tones,)
        Tone frequencies [Hz], increasing.
    """
    lo, hi = (float(b) for b in band)
    if not 0 <= lo < hi:
        raise ValueError(f"band must satisfy 0 <= f_lo < f_hi (got {lo!r}, {hi!r} Hz)")
    period = _positive("period", period, "s")
    if int(n_tones) != n_tones or n_tones < 1:
        raise ValueError(f"n_tones must be a positive integer (got {n_tones!r})")
    n_tones = int(n_tones)
    # The 1e-9 slack keeps band edges that are exact harmonics inside despite rounding.
    k_lo = max(1, math.ceil(lo * period - 1e-9))
    k_hi = math.floor(hi * period + 1e-9)
    available = k_hi - k_lo + 1
    if available < n_tones:
        raise ValueError(
            f"band {lo:g}-{hi:g} Hz holds only {max(available, 0)} harmonics of 1/period ="
            f" {1 / period:g} Hz, fewer than n_tones = {n_tones}; widen the band or lengthen"
            " the period")
    if spacing == "linear":
        k = np.round(np.linspace(k_lo, k_hi, n_tones)).astype(int)
    elif spacing == "log":
        target = np.geomspace(k_lo, k_hi, n_tones)
        k = np.empty(n_tones, dtype=int)
        for j, kt in enumerate(target):
            # Low tones crowd onto the same harmonic; push each to the next free one, and
            # pull down from the top so that the last tones still fit under k_hi.
            k[j] = min(max(round(kt), k[j - 1] + 1 if j else k_lo), k_hi - (n_tones - 1 - j))
    else:
        raise ValueError(f"spacing must be 'linear' or 'log' (got {spacing!r})")
    return k / period


def crest_factor(x: np.ndarray) -> float:
    """Peak over RMS of the zero-mean part of ``x`` (dimensionless, >= 1).

    Parameters
    ----------
    x : array_like, shape (N,)
        Signal samples.

    Returns
    -------
    float
        ``max|x - mean(x)| / rms(x - mean(x))``.
    """
    x = np.asarray(x, dtype=float)
    x = x - x.mean()
    return float(np.max(np.abs(x)) / np.sqrt(np.mean(x**2)))


def _schroeder_phases(n: int) -> np.ndarray:
    j = np.arange(1, n + 1)
    return -np.pi * j * (j - 1) / n  # Schroeder (1970), flat amplitude spectrum


def _reduce_crest(k: np.ndarray, phases: np.ndarray, iterations: int) -> np.ndarray:
    """Lower the crest factor of sum_j cos(2 pi k_j t / T + phi_j) by clipping and re-phasing.

    Van der Ouderaa, Schoukens, Renneboog (1988): clip the time signal, keep the phases of its
    spectrum at the tones, restore unit amplitudes, repeat; the best phases seen are returned.
    """
    n_fft = 1 << max(10, int(np.ceil(np.log2(16 * (int(k.max()) + 1)))))
    spectrum = np.zeros(n_fft // 2 + 1, dtype=complex)
    best, best_crest = phases, np.inf
    for _ in range(iterations + 1):
        spectrum[:] = 0
        spectrum[k] = np.exp(1j * phases)
        x = np.fft.irfft(spectrum, n_fft)
        crest = np.max(np.abs(x)) / np.sqrt(np.mean(x**2))
        if crest < best_crest:
            best, best_crest = phases, crest
        # Clipping at 80 % of the peak converged best over 20-tone linear and log grids.
        level = 0.8 * np.max(np.abs(x))
        phases = np.angle(np.fft.rfft(np.clip(x, -level, level))[k])
    return best


def multisine(t: np.ndarray, freqs_or_band: Sequence[float], n_tones: int | None = None,
              offset: float = 60e3, amplitude: float = 50e3, seed: int | None = None, *,
              phases: str = "schroeder", period: float | None = None, spacing: str = "linear",
              crest_iterations: int = 300) -> np.ndarray:
    """Sum of equal-amplitude cosines, scaled so that its peak over ``t`` is ``amplitude``.

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample times [s].
    freqs_or_band : sequence of float
        With ``n_tones=None``: the tone frequencies [Hz]. Otherwise ``(f_lo, f_hi)`` [Hz]: the
        band holding ``n_tones`` harmonics of ``1 / period`` (:func:`multisine_frequencies`).
    n_tones : int, optional
        Number of tones in the band.
    offset, amplitude : float
        Mean [Pa] and peak deviation from it [Pa]: ``max|p - offset| == amplitude`` on ``t``.
    seed : int, optional
        Seed of the random phases (``phases="random"`` only, where it is required).
    phases : {"schroeder", "random"}
        Starting phases: Schroeder's ``-pi j (j - 1) / n``, or seeded uniform random phases.
        Either is then improved by ``crest_iterations`` of clipping-based crest-factor
        reduction when the tones are harmonics of ``1 / period``; the crest factor returned
        is never above that of the starting phases.
    period : float, optional
        Period [s]; default ``N * dt`` of a uniformly sampled ``t`` (one record = one period).
    spacing : {"linear", "log"}
        Spread of the tones over the band.
    crest_iterations : int
        Iterations of crest-factor reduction (0 keeps the starting phases).

    Returns
    -------
    numpy.ndarray, shape (N,)
        Pressure setpoints [Pa]. Over whole periods, the spectrum of ``p - offset`` is zero
        away from the tones.
    """
    t = np.asarray(t, dtype=float)
    amplitude = _nonnegative("amplitude", amplitude, "Pa")
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"t must have shape (N,) with N >= 2 (got {t.shape})")
    if period is None:
        dt = np.diff(t)
        if not np.allclose(dt, dt[0], rtol=1e-9, atol=0):
            raise ValueError("t is not uniformly sampled; give the multisine period explicitly")
        period = t.size * float(dt[0])
    period = _positive("period", period, "s")
    if n_tones is None:
        freqs = np.asarray(freqs_or_band, dtype=float).ravel()
        if freqs.size == 0 or np.any(freqs <= 0) or not np.all(np.isfinite(freqs)):
            raise ValueError(f"tone frequencies must be > 0 Hz (got {freqs.tolist()})")
    else:
        freqs = multisine_frequencies(freqs_or_band, n_tones, period, spacing)
    if phases == "schroeder":
        phi = _schroeder_phases(freqs.size)
    elif phases == "random":
        if seed is None:
            raise ValueError("random multisine phases need a seed (runs must be reproducible)")
        phi = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, freqs.size)
    else:
        raise ValueError(f"phases must be 'schroeder' or 'random' (got {phases!r})")
    k = freqs * period
    if crest_iterations > 0 and freqs.size > 1 and np.allclose(k, np.round(k), rtol=0,
                                                               atol=1e-6):
        phi = _reduce_crest(np.round(k).astype(int), phi, int(crest_iterations))
    s = np.zeros_like(t)
    for f, p in zip(freqs, phi):
        s += np.cos(2.0 * np.pi * f * t + p)
    peak = np.max(np.abs(s))
    return offset + (amplitude / peak) * s if peak > 0 else np.full_like(t, offset)


def step_train(t: np.ndarray, levels: Sequence[float] | None = None, dwell: float = 3.0, *,
               low: float | None = None, high: float | None = None, n_steps: int | None = None,
               seed: int | None = None) -> np.ndarray:
    """Piecewise-constant pressure: each level held for ``dwell`` seconds, cycled.

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample times [s], ``t >= 0``; level ``j`` holds on ``[j dwell, (j + 1) dwell)``.
    levels : sequence of float, optional
        Pressure levels [Pa], in order.
    dwell : float
        Hold time of each level [s].
    low, high, n_steps : float, float, int, optional
        Instead of ``levels``: ``n_steps`` levels evenly spaced from ``low`` to ``high`` [Pa].
    seed : int, optional
        If given, the levels are visited in a random order drawn with this seed (the same
        order in every cycle); otherwise in the given (or increasing) order.

    Returns
    -------
    numpy.ndarray, shape (N,)
        Pressure setpoints [Pa].
    """
    t = np.asarray(t, dtype=float)
    dwell = _positive("dwell", dwell, "s")
    if levels is not None:
        if low is not None or high is not None or n_steps is not None:
            raise ValueError("give either levels or (low, high, n_steps), not both")
        values = np.asarray(levels, dtype=float).ravel()
    else:
        if low is None or high is None or n_steps is None:
            raise ValueError("give levels, or all of low, high and n_steps")
        if int(n_steps) != n_steps or n_steps < 1:
            raise ValueError(f"n_steps must be a positive integer (got {n_steps!r})")
        values = np.linspace(float(low), float(high), int(n_steps))
    if values.size == 0 or not np.all(np.isfinite(values)):
        raise ValueError(f"step levels must be finite pressures in Pa (got {values.tolist()})")
    if seed is not None:
        values = np.random.default_rng(seed).permutation(values)
    if np.any(t < 0):
        raise ValueError("step_train needs t >= 0 s")
    # The relative slack puts a sample exactly on a boundary (t = j * dwell) in step j, as the
    # half-open intervals say, despite rounding in t.
    index = np.floor(t / dwell * (1 + 1e-12)).astype(np.int64) % values.size
    return values[index]


# --------------------------------------------------------------------------------------------
# programmes


@dataclasses.dataclass(frozen=True)
class Programme:
    """An excitation programme for one identification experiment.

    Parameters
    ----------
    kind : {"chirp", "multisine", "step_train"}
        Signal on the excited actuators.
    actuators : int, sequence of int, or "all"
        Excited actuators, numbered 1-3 as in the paper and the log columns (``p_cmd_1``).
    offset : float
        Mean pressure of the excitation [Pa].
    amplitude : float
        Peak deviation from ``offset`` [Pa]; step trains span ``offset +- amplitude``.
    band : (float, float)
        Frequency band [Hz]: sweep range of a chirp (``f0, f1``), tone band of a multisine;
        unused by step trains.
    duration : float
        Length [s].
    sample_rate : float
        Setpoint rate [Hz] (the rig loop runs at 1 kHz).
    seed : int, optional
        Seed for random multisine phases (required there) and random step order.
    base_pressure : float, optional
        Pressure held on the actuators not excited [Pa]; default ``offset``, so the arm
        oscillates about a straight pose.
    params : mapping
        Kind-specific options: chirp ``method`` ("linear" | "logarithmic"), ``phi`` [deg];
        multisine ``n_tones`` (20), ``phases`` ("schroeder" | "random"), ``spacing``
        ("linear" | "log"), ``crest_iterations``; step train ``n_steps`` (8), ``dwell`` [s]
        (3.0), or explicit ``levels`` [Pa].

    Raises
    ------
    ValueError
        On a negative amplitude, setpoints outside the regulator range
        [:data:`P_MIN`, :data:`P_MAX`], ``f1 <= f0``, a band above Nyquist, an unknown kind,
        actuator or parameter.
    """

    kind: str = "chirp"
    actuators: int | str | tuple[int, ...] = 1
    offset: float = 60e3
    amplitude: float = 50e3
    band: tuple[float, float] = (0.05, 3.0)
    duration: float = 60.0
    sample_rate: float = 1000.0
    seed: int | None = None
    base_pressure: float | None = None
    params: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown programme kind {self.kind!r}; known: {', '.join(KINDS)}")
        unknown = sorted(set(self.params) - set(KINDS[self.kind]))
        if unknown:
            raise ValueError(f"unknown parameter(s) {', '.join(map(repr, unknown))} for a"
                             f" {self.kind}; allowed: {', '.join(KINDS[self.kind])}")
        self.excited  # validates actuators
        _positive("duration", self.duration, "s")
        _positive("sample_rate", self.sample_rate, "Hz")
        amplitude = float(self.amplitude)
        if not (amplitude >= 0 and math.isfinite(amplitude)):
            raise ValueError(f"amplitude must be >= 0 Pa (got {self.amplitude!r})")
        if self.kind == "step_train" and "levels" in self.params:
            levels = np.asarray(self.params["levels"], dtype=float).ravel()
            if levels.size == 0:
                raise ValueError("step_train levels must hold at least one pressure in Pa")
            lo, hi = float(levels.min()), float(levels.max())
            _check_range("step level", lo, hi)
        else:
            lo, hi = self.offset - amplitude, self.offset + amplitude
            if lo < P_MIN:
                raise ValueError(f"offset - amplitude = {lo:g} Pa is below the regulator minimum"
                                 f" {P_MIN:g} Pa (offset {self.offset:g} Pa, amplitude"
                                 f" {amplitude:g} Pa)")
            if hi > P_MAX:
                raise ValueError(f"offset + amplitude = {hi:g} Pa is above the regulator maximum"
                                 f" {P_MAX:g} Pa (offset {self.offset:g} Pa, amplitude"
                                 f" {amplitude:g} Pa)")
        if self.base_pressure is not None:
            _check_range("base_pressure", float(self.base_pressure), float(self.base_pressure))
        if self.kind != "step_train":
            f0, f1 = (float(f) for f in self.band)
            if not f1 > f0:
                raise ValueError(f"band must satisfy f0 < f1 (got f0 = {f0:g} Hz,"
                                 f" f1 = {f1:g} Hz)")
            if f0 < 0:
                raise ValueError(f"band lower edge must be >= 0 Hz (got {f0:g} Hz)")
            nyquist = self.sample_rate / 2
            if f1 >= nyquist:
                raise ValueError(f"band upper edge {f1:g} Hz is not below the Nyquist frequency"
                                 f" {nyquist:g} Hz (sample_rate {self.sample_rate:g} Hz)")
        if self.kind == "multisine" and self.params.get("phases", "schroeder") == "random" \
                and self.seed is None:
            raise ValueError("a multisine with random phases needs a seed")
        # Fail now, not half-way into an experiment, on anything the signal itself rejects.
        self._signal(np.arange(2) / self.sample_rate)

    @property
    def excited(self) -> tuple[int, ...]:
        """Excited actuators, 1-based, increasing."""
        a = self.actuators
        if isinstance(a, str):
            if a != "all":
                raise ValueError(f"actuators must be 1, 2, 3, a sequence of them or 'all'"
                                 f" (got {a!r})")
            return (1, 2, 3)
        seq = (a,) if isinstance(a, (int, np.integer)) else tuple(a)
        if not seq or any(not isinstance(i, (int, np.integer)) or i not in (1, 2, 3)
                          for i in seq) or len(set(seq)) != len(seq):
            raise ValueError(f"actuators must be 1, 2, 3 (numbered as in the paper), a sequence"
                             f" of them or 'all' (got {a!r})")
        return tuple(sorted(int(i) for i in seq))

    @property
    def n_samples(self) -> int:
        """Number of setpoints, ``round(duration * sample_rate)``."""
        return int(round(self.duration * self.sample_rate))

    def _signal(self, t: np.ndarray) -> np.ndarray:
        p = dict(self.params)
        if self.kind == "chirp":
            f0, f1 = self.band
            return chirp(t, f0, f1, self.duration, p.get("method", "linear"), self.offset,
                         self.amplitude, p.get("phi", -90.0))
        if self.kind == "multisine":
            return multisine(t, self.band, p.get("n_tones", 20), self.offset, self.amplitude,
                             self.seed, phases=p.get("phases", "schroeder"),
                             period=self.n_samples / self.sample_rate,
                             spacing=p.get("spacing", "linear"),
                             crest_iterations=p.get("crest_iterations", 300))
        dwell = p.get("dwell", 3.0)
        if "levels" in p:
            return step_train(t, p["levels"], dwell, seed=self.seed)
        return step_train(t, dwell=dwell, low=self.offset - self.amplitude,
                          high=self.offset + self.amplitude, n_steps=p.get("n_steps", 8),
                          seed=self.seed)

    def sample(self) -> tuple[np.ndarray, np.ndarray]:
        """Sample the programme.

        Returns
        -------
        t : numpy.ndarray, shape (N,)
            Times ``k / sample_rate`` [s], ``N = round(duration * sample_rate)``.
        p : numpy.ndarray, shape (N, 3)
            Pressure setpoints [Pa] of actuators 1-3 (column j is actuator j + 1); the
            actuators not excited hold ``base_pressure``.
        """
        t = np.arange(self.n_samples) / self.sample_rate
        base = self.offset if self.base_pressure is None else self.base_pressure
        p = np.full((t.size, 3), float(base))
        s = self._signal(t)
        for i in self.excited:
            p[:, i - 1] = s
        return t, p

    def as_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON-serialisable), e.g. for a log's ``meta["extra"]``."""
        d = dataclasses.asdict(self)
        d["band"] = list(self.band)
        d["actuators"] = self.actuators if isinstance(self.actuators, (int, str)) \
            else list(self.actuators)
        d["params"] = {k: (np.asarray(v).tolist() if isinstance(v, (np.ndarray, list, tuple))
                           else v) for k, v in self.params.items()}
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Programme:
        """Inverse of :meth:`as_dict`; unknown keys raise."""
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - fields)
        if unknown:
            raise ValueError(f"unknown Programme field(s) {', '.join(map(repr, unknown))}")
        d = dict(d)
        if "band" in d:
            d["band"] = tuple(d["band"])
        if isinstance(d.get("actuators"), list):
            d["actuators"] = tuple(d["actuators"])
        return cls(**d)


def _check_range(name: str, lo: float, hi: float) -> None:
    if lo < P_MIN:
        raise ValueError(f"{name} {lo:g} Pa is below the regulator minimum {P_MIN:g} Pa")
    if hi > P_MAX:
        raise ValueError(f"{name} {hi:g} Pa is above the regulator maximum {P_MAX:g} Pa")
