"""Standard errors of a simulation-error fit: iid and HAC (autocorrelation-consistent)."""

from __future__ import annotations

import math

import numpy as np
import scipy.fft

__all__ = []

def _andrews_bandwidth(g: np.ndarray) -> float:
    """Andrews (1991) AR(1) plug-in bandwidth for the Bartlett kernel [samples].

    Each score component is standardised first, so that they weigh equally.
    """
    t = g.shape[0]
    num = 0.0
    den = 0.0
    for a in range(g.shape[1]):
        x = g[:, a]
        s = float(np.std(x))
        if s == 0.0:
            continue
        x = x / s
        rho = float(np.dot(x[1:], x[:-1]) / max(np.dot(x[:-1], x[:-1]), 1e-300))
        rho = min(max(rho, -0.999), 0.999)
        sig2 = float(np.var(x[1:] - rho * x[:-1]))
        num += 4.0 * rho ** 2 * sig2 ** 2 / ((1.0 - rho) ** 6 * (1.0 + rho) ** 2)
        den += sig2 ** 2 / (1.0 - rho) ** 4
    if den == 0.0:
        return 0.0
    return 1.1447 * (num / den * t) ** (1.0 / 3.0)


def _bartlett_lrv(g: np.ndarray, bandwidth: float) -> np.ndarray:
    """sum_{|l| <= L} (1 - |l| / (L + 1)) sum_t g_{t+l} g_t^T, by FFT (g (T, p))."""
    t, p = g.shape
    lag_max = int(min(math.floor(bandwidth), t - 1))
    if lag_max <= 0:
        return g.T @ g
    nfft = scipy.fft.next_fast_len(t + lag_max + 1)
    w = np.zeros(nfft)
    lags = np.arange(lag_max + 1)
    w[:lag_max + 1] = 1.0 - lags / (lag_max + 1.0)
    w[nfft - lag_max:] = w[1:lag_max + 1][::-1]
    wk = np.real(np.fft.fft(w))
    f = np.fft.fft(g, n=nfft, axis=0)
    s = (f * wk[:, None]).T @ f.conj() / nfft
    return np.real(s)


def _covariances(jac: np.ndarray, r: np.ndarray, offsets: np.ndarray, prewhiten: bool = True):
    """iid and HAC covariance of theta (p, p), plus diagnostics; jac, r in scaled units."""
    n, p = jac.shape
    dof = max(n - p, 1)
    u, sv, vt = np.linalg.svd(jac, full_matrices=False)
    tol = sv[0] * max(n, p) * np.finfo(float).eps if sv.size else 0.0
    inv_s = np.where(sv > tol, 1.0 / np.where(sv > tol, sv, 1.0), 0.0)
    a = (vt.T * inv_s ** 2) @ vt          # (J^T J)^-1 (pseudo-inverse if rank deficient)
    s2 = float(r @ r) / dof
    cov_iid = s2 * a
    # scores per time sample: the three channels of one sample are summed, so correlation
    # across channels at equal times is accounted for as well
    g = (jac.reshape(-1, 3, p) * r.reshape(-1, 3, 1)).sum(axis=1)
    s = np.zeros((p, p))
    bandwidths = []
    for e in range(offsets.size - 1):
        lrv, bw = _long_run_variance(g[offsets[e]:offsets[e + 1]], prewhiten)
        bandwidths.append(bw)
        s += lrv
    cov_hac = n / dof * (a @ s @ a)
    return cov_iid, cov_hac, {"rank": int(np.sum(sv > tol)), "n_parameters": p,
                              "condition_number": float(sv[0] / sv[-1]) if sv[-1] > 0
                              else math.inf, "hac_bandwidth_samples": bandwidths, "s2": s2}


def _long_run_variance(g: np.ndarray, prewhiten: bool = True) -> tuple[np.ndarray, float]:
    """Long-run variance sum_l E[g_t g_{t-l}^T] of scores g (T, p), and the bandwidth used.

    Andrews & Monahan (1992): prewhiten with a VAR(1) fit g_t = B g_{t-1} + e_t (singular
    values of B capped at 0.97, on standardised components so that the cap is scale-free),
    take the Bartlett/Andrews estimate of e, recolour with (I - B)^-1. Prewhitening removes
    most of the kernel estimator's downward bias for the strongly autocorrelated scores that
    smooth model errors or coloured sensor noise produce.
    """
    t, p = g.shape
    scale = np.std(g, axis=0)
    scale[scale == 0.0] = 1.0
    z = g / scale
    if prewhiten and t > 20 * p:
        coef, *_ = np.linalg.lstsq(z[:-1], z[1:], rcond=None)
        u, sv, vt = np.linalg.svd(coef.T)
        b = (u * np.minimum(sv, 0.97)) @ vt
        e = z[1:] - z[:-1] @ b.T
        bw = min(_andrews_bandwidth(e), e.shape[0] / 5.0)
        recolour = np.linalg.inv(np.eye(p) - b)
        lrv = recolour @ _bartlett_lrv(e, bw) @ recolour.T * (t / (t - 1.0))
    else:
        bw = min(_andrews_bandwidth(z), t / 5.0)
        lrv = _bartlett_lrv(z, bw)
    return lrv * np.outer(scale, scale), bw


def _acf(x: np.ndarray, max_lag: int) -> np.ndarray:
    x = x - x.mean()
    n = x.size
    nfft = scipy.fft.next_fast_len(2 * n)
    f = np.fft.rfft(x, nfft)
    c = np.fft.irfft(f * f.conj(), nfft)[:max_lag + 1]
    return c / c[0] if c[0] > 0 else np.zeros(max_lag + 1)


def _integrated_time(acf: np.ndarray) -> float:
    """Integrated autocorrelation time 1 + 2 sum rho_l, summed up to the first negative lag."""
    neg = np.flatnonzero(acf[1:] <= 0)
    stop = neg[0] + 1 if neg.size else acf.size
    return float(1.0 + 2.0 * np.sum(acf[1:stop]))
