"""Smoothness of a speed profile: SPARC, dimensionless jerk and log dimensionless jerk.

The three functions follow the definitions of Balasubramanian et al. (2012, 2015) and the
discretisation of their reference implementation (``smoothness.py``), so that the published
example reproduces: for ``v = exp(-5 t^2)``, ``t = -1, -0.99, ..., 0.99`` sampled at 100 Hz,
``sparc(v, 100) = -1.41403``, ``dimensionless_jerk(v, 100) = -335.74684`` and
``log_dimensionless_jerk(v, 100) = -5.81636``. Each returns NaN where the value does not exist
(a still profile); callers report that as missing, never as a number. See docs/metrics.md.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

SPARC_PADLEVEL = 4
"""Zero padding: the FFT length is 2 ** (ceil(log2(N)) + padlevel) (reference default)."""
SPARC_FC_HZ = 10.0
"""The highest frequency SPARC looks at, Hz (reference default)."""
SPARC_AMP_TH = 0.05
"""Amplitude threshold on the normalised spectrum that sets the adaptive cut-off (reference)."""


def _speed(speed: ArrayLike) -> np.ndarray:
    v = np.asarray(speed, dtype=np.float64)
    if v.ndim != 1:
        raise ValueError(f"a speed profile must be 1-D, got shape {v.shape}")
    return v


def sparc(
    speed: ArrayLike,
    fs: float,
    padlevel: int = SPARC_PADLEVEL,
    fc: float = SPARC_FC_HZ,
    amp_th: float = SPARC_AMP_TH,
) -> float:
    """Spectral arc length of a speed profile (dimensionless, <= 0; closer to 0 is smoother).

    ``speed`` (N,) float, any unit (SPARC is amplitude-free); ``fs``: sampling rate, Hz.
    NaN when the profile is still (zero spectrum), shorter than 2 samples or not finite.

    With ``V(f)`` the magnitude of the zero-padded FFT normalised by its maximum,
    ``f_c`` the last frequency <= ``fc`` where ``V >= amp_th`` and ``f_0`` the first::

        SPARC = - sum_k sqrt( (Δf_k / (f_c - f_0))^2 + (ΔV_k)^2 )     over f_0 <= f_k <= f_c

    the length of the spectrum's curve with the frequency axis scaled to [0, 1].
    """
    v = _speed(speed)
    if v.size < 2 or not np.all(np.isfinite(v)):
        return math.nan
    nfft = int(2 ** (math.ceil(math.log2(v.size)) + padlevel))
    f = np.arange(nfft) * (fs / nfft)
    # Only frequencies <= fc are ever used: rfft covers [0, fs/2], which holds them (fc < fs/2)
    # or holds all the one-sided spectrum there is (the reference's full FFT repeats it).
    M = np.abs(np.fft.rfft(v, nfft))
    f = f[: M.size]
    peak = M.max()
    if not peak > 0.0:
        return math.nan
    M = M / peak
    band = f <= fc
    f_sel, M_sel = f[band], M[band]
    above = np.flatnonzero(M_sel >= amp_th)
    f_sel = f_sel[above[0] : above[-1] + 1]
    M_sel = M_sel[above[0] : above[-1] + 1]
    if f_sel.size < 2:
        # The whole spectrum above the threshold is one bin: a flat line of length 0.
        return 0.0
    df = np.diff(f_sel) / (f_sel[-1] - f_sel[0])
    return float(-np.sum(np.sqrt(df * df + np.diff(M_sel) ** 2)))


def jerk_integral(speed: ArrayLike, fs: float) -> tuple[float, float, float]:
    """The three terms of the dimensionless jerk of one profile, as the reference sums them.

    Returns ``(duration_s, peak_speed, integral)``: ``duration_s = N / fs``, ``peak_speed =
    max |v|`` and ``integral = sum (Δ²v / dt²)² · dt`` (the squared second derivative of the
    speed integrated over the profile). Pooling these over several segments gives one
    dimensionless jerk for all of them (see :func:`dimensionless_jerk_from_terms`).
    """
    v = _speed(speed)
    dt = 1.0 / fs
    d2v = np.diff(v, 2) / (dt * dt)
    return v.size * dt, float(np.max(np.abs(v))) if v.size else 0.0, float(np.sum(d2v * d2v) * dt)


def dimensionless_jerk_from_terms(duration_s: float, peak_speed: float, integral: float) -> float:
    """Eq. (Hogan & Sternad 2009, peak-speed form): ``DJ = -(T^3 / v_peak^2) · ∫ (d²v/dt²)² dt``.

    NaN when the peak speed is 0 (a still tip: no movement to be smooth or not).
    """
    if not peak_speed > 0.0 or not math.isfinite(integral):
        return math.nan
    return -(duration_s**3) / (peak_speed * peak_speed) * integral


def dimensionless_jerk(speed: ArrayLike, fs: float) -> float:
    """Dimensionless jerk of a speed profile (<= 0; closer to 0 is smoother).

    ``DJ = -(T^3 / v_peak^2) · sum (Δ²v/dt²)^2 · dt`` with ``T = N / fs``; NaN for fewer than
    3 samples, a non-finite profile or a still one.
    """
    v = _speed(speed)
    if v.size < 3 or not np.all(np.isfinite(v)):
        return math.nan
    return dimensionless_jerk_from_terms(*jerk_integral(v, fs))


def log_dimensionless_jerk_from_dj(dj: float) -> float:
    """``LDLJ = -ln |DJ|``; NaN when DJ is NaN or 0 (a constant speed: LDLJ would be +inf)."""
    if not math.isfinite(dj) or dj == 0.0:
        return math.nan
    return -math.log(abs(dj))


def log_dimensionless_jerk(speed: ArrayLike, fs: float) -> float:
    """Log dimensionless jerk of a speed profile: ``LDLJ = -ln |DJ|`` (more negative: jerkier)."""
    return log_dimensionless_jerk_from_dj(dimensionless_jerk(speed, fs))
