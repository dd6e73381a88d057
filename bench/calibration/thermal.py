"""Temperature: a linear drift of offset and scale per axis, fitted or only detected.

Model (about the reference temperature t_ref, the median of the data's ``temp_c``):

    B = K · diag(1 + k_T·ΔT) · (m − b − b_T·ΔT),    ΔT = T − t_ref

six parameters: b_T (µT/°C, ``db_dT_uT_per_c``) and k_T (1/°C, ``dk_dT_per_c``), per raw
axis.  K and b are the calibration at t_ref.  A sensor whose raw gain drifts by s per °C
(m = (1 + sΔT)·K⁻¹B + b + b_T·ΔT) has k_T ≈ −s.

Modes (``calibrate(..., thermal=…)``):

* ``off``: no thermal model, no check;
* ``linear``: fit the 18 parameters (12 + 6) with the classical solver, whatever the span
  (with a warning when the data do not determine them);
* ``auto``: fit when the data determine the drift — the **rule**: the temperature span
  (5th to 95th percentile) is at least ``MIN_SPAN_C`` *and* the fit is well conditioned:
  every coefficient's standard uncertainty, times the span, moves a reading by at most
  ``MAX_DRIFT_UNCERTAINTY`` × the noise (a temperature that changes in step with the
  attitude fails this).  Otherwise only **detect** (``detect``: an F-test of the
  residuals against ΔT times attitude features) and say so in a note.

This bench has no temperature chamber: most runs span 1–2 °C.  The result always says what
range was covered (``span_c``, ``range_c``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from bench.calibration.chunks import spans
from bench.calibration.lm import fit_lm
from bench.calibration.numerics import rank_tolerance, stacked_r
from bench.calibration.params import unpack
from bench.calibration.residuals import FieldResiduals

Array = NDArray[np.float64]
MODES = ("auto", "off", "linear")
MIN_SPAN_C = 5.0
MAX_DRIFT_UNCERTAINTY = 0.25
DETECT_F = 10.0
DETECT_DRIFT = 0.5


@dataclass
class Thermal:
    """What the calibration did about temperature (the JSON ``thermal`` object)."""

    model: str  # "linear" (fitted) or "off"
    t_ref_c: float | None = None
    db_dT_uT_per_c: Array | None = None
    dk_dT_per_c: Array | None = None
    detected: bool | None = None  # residuals track temperature (None: not checked)
    span_c: float | None = None  # 5th–95th percentile spread of temp_c
    range_c: tuple[float, float] | None = None  # min, max of temp_c

    def to_dict(self) -> dict:
        def listed(a: Array | None) -> list[float] | None:
            return None if a is None else [float(x) for x in a]

        return {"model": self.model, "t_ref_c": self.t_ref_c,
                "db_dT_uT_per_c": listed(self.db_dT_uT_per_c),
                "dk_dT_per_c": listed(self.dk_dT_per_c), "detected": self.detected,
                "span_c": self.span_c,
                "range_c": None if self.range_c is None else list(self.range_c)}

    def raw_at_reference(self, m: Array, temp_c: Array | None, b: Array) -> Array:
        """Readings as the sensor would give them at t_ref: B = K(m' − b) holds for them."""
        if self.model != "linear" or temp_c is None:
            return m
        dT = (temp_c - self.t_ref_c)[:, None]
        return b + (1.0 + self.dk_dT_per_c * dT) * (m - b - self.db_dT_uT_per_c * dT)


def coverage(temp_c: Array | None) -> Thermal:
    """The temperature range covered, before any decision."""
    if temp_c is None or len(temp_c) == 0:
        return Thermal("off")
    lo, hi = np.percentile(temp_c, [5.0, 95.0])
    return Thermal("off", float(np.median(temp_c)), span_c=float(hi - lo),
                   range_c=(float(np.min(temp_c)), float(np.max(temp_c))))


class ThermalResiduals(FieldResiduals):
    """``FieldResiduals`` over the 18 parameters (θ, b_T, k_T)."""

    n_params = 18

    def __init__(self, g: Array, m: Array, temp_c: Array, t_ref_c: float, field_uT: float,
                 dip_deg: float, weights: Array | None = None) -> None:
        super().__init__(g, m, field_uT, dip_deg, weights)
        self.dT = np.asarray(temp_c, float) - t_ref_c

    def _parts(self, p: Array, sl: slice) -> tuple[Array, Array, Array, Array, Array]:
        K, b = unpack(p[:12])
        bT, kT = p[12:15], p[15:18]
        dT = self.dT[sl, None]
        w = self.m[sl] - b - bT * dT  # offset-corrected raw
        gain = 1.0 + kT * dT
        u = w * gain
        return K, w, gain, u, u @ K.T

    def field(self, p: Array, sl: slice = slice(None)) -> Array:
        return self._parts(p, sl)[4]

    def _jacobian_rows(self, p: Array, sl: slice) -> tuple[Array, Array]:
        K, w, gain, u, B = self._parts(p, sl)
        n = len(u)
        dT = self.dT[sl, None]
        rows = []
        for direction in (B / np.linalg.norm(B, axis=1, keepdims=True), self.g_unit[sl]):
            J = np.empty((n, 18))
            J[:, :9] = (direction[:, :, None] * u[:, None, :]).reshape(n, 9)
            dK = direction @ K  # ∂r/∂u
            J[:, 9:12] = -dK * gain
            J[:, 12:15] = -dK * gain * dT
            J[:, 15:18] = dK * w * dT
            rows.append(J)
        J_mag, J_dot = rows
        J_mag *= self.sqrt_w[sl, None]
        J_dot *= (self.dot_weight * self.sqrt_w[sl])[:, None]
        return J_mag, J_dot


def fit_linear(g: Array, m: Array, temp_c: Array, theta: Array, field_uT: float,
               dip_deg: float, weights: Array | None = None) -> tuple[Array, Thermal, int]:
    """Fit the 18 parameters from a 12-parameter solution: (θ at t_ref, model, nfev)."""
    cover = coverage(temp_c)
    res = ThermalResiduals(g, m, temp_c, cover.t_ref_c, field_uT, dip_deg, weights)
    fit = fit_lm(res, np.concatenate([theta, np.zeros(6)]))
    p = fit.theta
    model = Thermal("linear", cover.t_ref_c, p[12:15].copy(), p[15:18].copy(),
                    span_c=cover.span_c, range_c=cover.range_c)
    return p[:12].copy(), model, fit.evaluations


def determined(g: Array, m: Array, temp_c: Array, theta: Array, field_uT: float,
               dip_deg: float, noise_uT: float, weights: Array | None = None) -> bool:
    """The conditioning half of the auto rule, from the 18-parameter Jacobian at θ."""
    cover = coverage(temp_c)
    res = ThermalResiduals(g, m, temp_c, cover.t_ref_c, field_uT, dip_deg, weights)
    # The covariance (JᵀJ)⁻¹σ² from the SVD of J's triangular factor with its columns
    # scaled to unit norm, not inv(JᵀJ): when temperature moves with the attitude, JᵀJ is
    # singular in exact arithmetic and inv() either raised or returned huge entries of
    # either sign (a negative variance clamped to 0 read as "determined").  A smallest
    # singular value within the rank tolerance (numerics: max(2N, 18)·ε·σ_max) means a
    # direction with no information: not determined.
    R, _ = res.triangular(np.concatenate([theta, np.zeros(6)]))
    norms = np.linalg.norm(R, axis=0)
    norms[norms == 0] = 1.0
    _, s, Vt = np.linalg.svd(R / norms)
    if len(s) < 18 or s[-1] <= rank_tolerance((2 * len(m), 18), float(s[0])):
        return False
    variance = np.sum((Vt / s[:, None]) ** 2, axis=0) / norms**2 * noise_uT**2
    sd = np.sqrt(variance[12:])
    # a coefficient's uncertainty × span, as a reading change (µT): b_T directly, k_T
    # through the size of the readings it scales
    scale = np.concatenate([np.ones(3), np.max(np.abs(m - theta[9:]), axis=0)])
    return bool(np.all(sd * scale * cover.span_c <= MAX_DRIFT_UNCERTAINTY * noise_uT))


def detect(channels: list[Array], temp_c: Array, m: Array, noise_uT: float
           ) -> tuple[bool, float]:
    """Do the residuals track temperature?  (detected, largest drift over the data, µT).

    A drift of offset or scale does not move every residual the same way: its sign and
    size follow the attitude (δ‖B‖ ≈ û·K·b_T·ΔT).  So each residual channel is regressed
    on attitude features A (1, û, û⊗û of the raw reading's direction) with and without
    ΔT·A, and the extra fit judged by an F-test: detected when F > ``DETECT_F`` and the
    fitted temperature part reaches ``DETECT_DRIFT`` × the noise.
    """
    dT = temp_c - np.median(temp_c)
    if not np.any(dT):
        return False, 0.0
    centre = np.median(m, axis=0)
    n_a = _features(m[:1], centre).shape[1]
    k = 2 * n_a
    # The triangular factor of [X | r_1 … r_c] a block at a time (no N × 22 matrix):
    # [X | r_i] = Q·R[:, X and r_i], so every least squares below is a small one on R,
    # and its residual sum of squares a norm (not rᵀr − coef·Xᵀr: the features are exactly
    # dependent, 1 = x² + y² + z², and that subtraction was rounding where the fit is good).
    R = stacked_r((np.column_stack([_design(m[sl], centre, dT[sl]), *[r[sl] for r in channels]])
                   for sl in spans(len(m))), k + len(channels))
    norms = np.linalg.norm(R[:, :k], axis=0)  # the features' norms (Q keeps them)
    norms[norms == 0] = 1.0
    X = R[:, :k] / norms  # unit columns: the rank tolerance is then relative to each
    found, drift = False, 0.0
    for i, r in enumerate(channels):
        rss_a, rank_a, _ = _reduced(X[:, :n_a], R[:, k + i], len(r))
        rss_f, rank_f, coef = _reduced(X, R[:, k + i], len(r))
        coef = coef / norms
        df1, df2 = rank_f - rank_a, len(r) - rank_f
        if df1 <= 0 or df2 <= 0 or rss_f <= 0:
            continue
        f_stat = (rss_a - rss_f) / df1 / (rss_f / df2)
        part = np.concatenate([np.abs(_design(m[sl], centre, dT[sl])[:, n_a:] @ coef[n_a:])
                               for sl in spans(len(m))])
        p99 = float(np.percentile(part, 99))
        drift = max(drift, p99)
        found |= f_stat > DETECT_F and p99 >= DETECT_DRIFT * noise_uT
    return bool(found), drift


def _features(m: Array, centre: Array) -> Array:
    d = m - centre
    u = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    x, y, z = u.T
    return np.column_stack([np.ones(len(u)), x, y, z, x * x, y * y, z * z, x * y, x * z,
                            y * z])


def _design(m: Array, centre: Array, dT: Array) -> Array:
    A = _features(m, centre)
    return np.hstack([A, A * dT[:, None]])


def _reduced(X: Array, y: Array, n: int) -> tuple[float, int, Array]:
    """Least squares on the triangular factor of n samples (unit columns): (residual sum
    of squares, rank, coefficients).  Directions below the rank tolerance (numerics:
    max(n, k)·ε, relative) are null: the exact dependence 1 = x² + y² + z² sits at ~ε."""
    coef, _, rank, _ = np.linalg.lstsq(X, y, rcond=rank_tolerance((n, X.shape[1]), 1.0))
    r = X @ coef - y
    return float(r @ r), int(rank), coef


@dataclass
class Step:
    """The thermal step's outcome for ``calibrate``."""

    theta: Array
    thermal: Thermal
    evaluations: int = 0
    notes: list[str] | None = None
    warnings: list[str] | None = None


def step(mode: str, can_fit: bool, g: Array, m: Array, temp_c: Array | None, theta: Array,
         channels: list[Array], kept: NDArray[np.bool_], noise_uT: float, field_uT: float,
         dip_deg: float) -> Step:
    """Apply ``mode`` to a solution θ whose residual ``channels`` are given (µT, per
    sample; ``kept`` marks the samples the fit used).  ``can_fit``: the method can take
    the 18-parameter model (the classical full fit); otherwise only detection."""
    cover = coverage(temp_c)
    if mode == "off" or temp_c is None:
        cover.t_ref_c = None
        return Step(theta, cover, notes=[], warnings=[])
    noise_uT = max(noise_uT, 1e-3)
    found, drift = detect([c[kept] for c in channels], temp_c[kept], m[kept], noise_uT)
    covered = (f"{cover.range_c[0]:.1f}–{cover.range_c[1]:.1f} °C "
               f"(5–95 % span {cover.span_c:.2f} °C)")
    weights = kept.astype(float)
    wide = cover.span_c >= MIN_SPAN_C
    if mode == "linear" or (can_fit and wide and determined(g, m, temp_c, theta, field_uT,
                                                                 dip_deg, noise_uT, weights)):
        theta, model, nfev = fit_linear(g, m, temp_c, theta, field_uT, dip_deg, weights)
        model.detected = found
        warnings = []
        if mode == "linear" and not (wide and determined(g, m, temp_c, theta, field_uT,
                                                         dip_deg, noise_uT, weights)):
            warnings.append(f"--thermal linear on {covered}: the data do not determine the "
                            f"drift (rule: span ≥ {MIN_SPAN_C:g} °C and a well-conditioned "
                            "fit); its coefficients are poorly known")
        ppm = ", ".join(f"{1e6 * k:+.0f}" for k in model.dk_dT_per_c)
        db = ", ".join(f"{x:+.4f}" for x in model.db_dT_uT_per_c)
        note = (f"thermal model fitted about {model.t_ref_c:.2f} °C over {covered}: offset "
                f"drift ({db}) µT/°C, scale drift ({ppm}) ppm/°C; K and b hold at "
                f"{model.t_ref_c:.2f} °C")
        return Step(theta, model, nfev, [note], warnings)
    cover.detected, cover.t_ref_c = found, None
    why = (f"the span is below {MIN_SPAN_C:g} °C" if not wide else
           "temperature and attitude change together (ill-conditioned)") if can_fit else \
        "this method has no thermal model"
    if found:
        note = (f"the residuals track temp_c (up to {drift:.2g} µT over {covered}, "
                f"{drift / noise_uT:.0f}× the noise); no thermal model fitted: {why} — hold "
                "the temperature steady or record over a wider range")
    else:
        note = f"temperature {covered}: the residuals do not track it; no thermal model fitted"
    return Step(theta, cover, notes=[note], warnings=[])
