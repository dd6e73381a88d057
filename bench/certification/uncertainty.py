"""Measurement uncertainty of the verification stations, for the calibration certificate
(issue 11, item 5).

**Measurand.** At each as-left station, the sub's error in total field (nT), dip,
inclination and azimuth (deg) against the *true* field and the *true* attitude: what a
conformity statement is about.  The estimate is the verification's own error
(``bench.reference.stations.station_errors``) against the stated reference and the encoders.

**Budget** (standard uncertainties, combined in quadrature, ``U = k·u_c`` with k = 2):

* ``fit`` — the 12 parameters' covariance at the solution, propagated to the station by a
  numerical Jacobian of the station arithmetic: ``u² = J_θ Σ_θ J_θᵀ``.  Σ_θ comes from the
  residual Jacobian of the same residual model the LM fit uses (``FieldResiduals``).  The
  textbook ``s²(JᵀJ)⁻¹`` assumes the 2N residuals independent; they are not (a sample's
  magnitude and dot residuals share its noise, correlation ≈ sin(dip) ≈ 0.8), and it then
  understates the total-field term by about 20 % against a Monte Carlo.  Σ_θ is therefore
  the sandwich ``A·(Σ_ab ŝ_ab J_aᵀJ_b)·A``, A = (JᵀJ)⁻¹, with ŝ the 2 × 2 covariance of the
  (magnitude, dot) residual pairs; ``FitCovariance.cov_iid`` keeps s²(JᵀJ)⁻¹.
* ``noise`` — the station mean's own scatter: the sample covariance of the station's raw
  magnetometer and gravity readings divided by n, through ∂q/∂m̄ and ∂q/∂ḡ.
* ``residual`` — the fit's lack of fit: the part of the per-reading residual variance s²
  that the sensor noise does not explain, ``u² = max(s² − σ_n², 0)`` with σ_n² the
  residual variance the stations' scatter predicts (isotropic, µT).  A model error does not
  average down over a station's samples, so it is counted in full at each station.  (Taking
  all of s here would count the noise twice, and hide a good survey's benefit.)
* ``encoder`` — the turntable encoders' standard uncertainty, sensitivity 1 for inclination
  (tilt) and azimuth (outer angle); none for total field and dip.
* ``reference`` — the reference's F, I, D standard uncertainties, sensitivity 1 for total
  field, dip and azimuth, common to all stations (systematic).  The fit used the stated
  reference and the check compares with it; the true field differs from it by the
  reference's error, which neither step can see.

**Monte Carlo** (GUM Supplement 1, ``monte_carlo``): each draw adds noise at the data's own
residual level to the raw calibration samples and reruns the LM fit, redraws the station
means from their scatter, a lack-of-fit error per station, the encoder angles and the true
field about the stated reference, and evaluates the same station arithmetic (vectorised
over draws).  The 95 % half-width per station and quantity is compared with U.

Not included: the thermal model's own parameter uncertainty (a calibration with a fitted
thermal model is handled at its reference temperature, thermal terms fixed), correlations
between stations (irrelevant to per-station U), effective degrees of freedom (k = 2 is
taken as about 95 %; the dominant terms are type B or have many degrees of freedom).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from decimal import ROUND_HALF_UP, Decimal
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bench.calibration import lm
from bench.calibration.api import CalibrationResult
from bench.calibration.chunks import spans
from bench.calibration.disturbance import flag_disturbed
from bench.calibration.numerics import EPS
from bench.calibration.observability import assess
from bench.calibration.params import N_PARAMS, pack, unpack
from bench.calibration.residuals import FieldResiduals
from bench.calibration.screening import screen
from bench.errors import UserInputError
from bench.geomag import ReferenceField
from bench.reference.angles import wrap180
from bench.reference.samples import SampleSet
from bench.reference.stations import CHECKS, station_errors

Array = NDArray[np.float64]

# the order of every (…, 4) axis: "total_field", "dip", "inclination", "azimuth"
QUANTITIES = tuple(c.quantity.replace(" ", "_") for c in CHECKS)
UNITS = tuple(c.unit for c in CHECKS)
COMPONENTS = ("fit", "noise", "residual", "encoder", "reference")  # the order of (…, 5)
COVERAGE_FACTOR = 2.0  # k = 2: about 95 % for a near-normal output
COVERAGE_PROBABILITY = 0.95  # the Monte Carlo's coverage interval
SIGNIFICANT_DIGITS = 2
MC_DRAWS = 2000
MIN_STATION_SAMPLES = 2  # a scatter needs two readings
# Two stations' U closer than this (relative) are tied for the certificate's maximum: U
# comes out ~1e-15 apart by SIMD path where it is equal in exact arithmetic, and the
# maximum is printed to two significant digits, so 1e-9 is far from both
MAXIMUM_TIE_RTOL = 1e-9

# PLACEHOLDER: the turntable encoders' standard uncertainty (deg, per axis).  The lab's
# ``[traceability]`` configuration section (another change) supplies the calibrated value
# from the encoders' certificate; until then this typical figure stands in, and a
# certificate must not be issued on it.
ENCODER_STANDARD_UNCERTAINTY_DEG = 0.01

# WMM2025 error model (the WMM2025 technical report's global uncertainty estimates, as
# pygeomag 1.x ships them in ``GeoMagUncertaintyResult``): F 138 nT, I 0.20°, and
# D = √(0.26² + (5417 nT / H)²)° with H the horizontal intensity.  Taken as standard
# uncertainties, as the issue does.
WMM2025_TOTAL_NT = 138.0
WMM2025_DIP_DEG = 0.20
WMM2025_DECLINATION_DEG = 0.26
WMM2025_DECLINATION_H_NT = 5417.0
LAB_FIELD_UT, LAB_DIP_DEG = 52.84, 53.83  # IGRF-14 at 35°N 113°E, 2025.5 (H ≈ 31 190 nT)

# Numerical-Jacobian steps: small against the quantities, large against rounding.
_STEP_THETA = 1e-6  # relative, floor 1 (K elements ~1, offsets ~10 µT)
_STEP_B_UT = 1e-4
_STEP_G_MS2 = 1e-5


class NotCertifiable(UserInputError):
    """The data cannot support an uncertainty statement (and so no certificate)."""


# --- the reference's uncertainty -----------------------------------------------------------

@dataclass(frozen=True)
class ReferenceUncertainty:
    """Standard uncertainties of the reference field: total field (nT), dip and
    declination (deg), and where they come from (for the certificate)."""

    total_nT: float  # noqa: N815 - unit suffix
    dip_deg: float
    declination_deg: float
    source: str

    def __post_init__(self) -> None:
        for name in ("total_nT", "dip_deg", "declination_deg"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise UserInputError(f"reference uncertainty {name} = {value!r}: give a "
                                     "finite standard uncertainty ≥ 0")

    @classmethod
    def survey(cls, total_nT: float, dip_deg: float, declination_deg: float,
               coverage_factor: float = 1.0, source: str = "site survey") -> ReferenceUncertainty:
        """A site survey's stated uncertainty; a survey quoting expanded uncertainties gives
        their ``coverage_factor`` (e.g. 2) and they are divided by it."""
        if not coverage_factor > 0:
            raise UserInputError(f"coverage factor {coverage_factor!r} must be positive")
        k = float(coverage_factor)
        note = "" if k == 1.0 else f" (stated as expanded, k = {k:g})"
        return cls(total_nT / k, dip_deg / k, declination_deg / k, source + note)

    def to_dict(self) -> dict:
        return {"total_nT": self.total_nT, "dip_deg": self.dip_deg,
                "declination_deg": self.declination_deg, "source": self.source}


def wmm2025_uncertainty(total_uT: float, dip_deg: float) -> ReferenceUncertainty:
    """The WMM2025 error model at a field of ``total_uT`` and ``dip_deg`` (D depends on H)."""
    h_nT = 1000.0 * total_uT * math.cos(math.radians(dip_deg))
    if h_nT <= 0:
        raise NotCertifiable("the horizontal field is zero: declination is undefined")
    d = math.hypot(WMM2025_DECLINATION_DEG, WMM2025_DECLINATION_H_NT / h_nT)
    return ReferenceUncertainty(WMM2025_TOTAL_NT, WMM2025_DIP_DEG, d,
                                f"WMM2025 error model (H = {h_nT:.0f} nT)")


WMM2025_AT_LAB = wmm2025_uncertainty(LAB_FIELD_UT, LAB_DIP_DEG)  # D ≈ 0.313°


def default_reference_uncertainty(reference: ReferenceField) -> ReferenceUncertainty:
    """The WMM2025 error model for a reference taken from WMM2025; anything given by hand (a
    survey) must come with its own stated uncertainty."""
    if reference.source.startswith("WMM2025"):
        return wmm2025_uncertainty(reference.total_uT, reference.dip_deg)
    raise UserInputError(f"the reference is not the model alone ({reference.source}): give "
                         "the survey's stated uncertainty (ReferenceUncertainty.survey)")


# --- inputs ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class CalibrationData:
    """The readings a calibration was fitted to, as the fit saw them."""

    g: Array
    m: Array
    field_uT: float
    dip_deg: float
    weights: Array | None = None  # 0 for samples the fit left out (disturbed stretches)
    notes: tuple[str, ...] = ()

    @classmethod
    def from_result(cls, samples: SampleSet, result: CalibrationResult) -> CalibrationData:
        """Redo what ``calibrate()`` did to the samples before its final fit: screen out
        outliers, bring readings to the thermal model's reference temperature, and (for
        ``auto``, which re-weights) leave out the disturbed stretches the residuals show."""
        if result.model != "full":
            raise NotCertifiable(
                f"the calibration fitted the {result.model} sub-model (single-axis data): "
                "its axial offset and scale are not determined, so no uncertainty budget or "
                "certificate can be given; record full-attitude data (a multi-position plan)")
        kept, _ = screen(samples, result.field_ref_uT, result.dip_ref_deg)
        m = result.thermal.raw_at_reference(kept.m, kept.temp_c, result.b)
        notes = []
        if result.thermal.model == "linear":
            notes.append("readings at the thermal model's reference temperature; its "
                         "coefficients' uncertainty is not in the budget")
        theta = pack(result.K, result.b)
        channels = list(FieldResiduals(kept.g, m, result.field_ref_uT,
                                       result.dip_ref_deg).raw(theta))
        flagged = flag_disturbed(channels) if result.method == "auto" else None
        weights = None
        if flagged is not None:
            weights = (~flagged).astype(float)
            notes.append(f"{int(flagged.sum())} disturbed samples left out, as the fit did")
        return cls(kept.g, m, result.field_ref_uT, result.dip_ref_deg, weights, tuple(notes))

    def residuals(self, m: Array | None = None) -> FieldResiduals:
        return FieldResiduals(self.g, self.m if m is None else m, self.field_uT, self.dip_deg,
                              weights=self.weights)

    @property
    def used(self) -> int:
        return len(self.m) if self.weights is None else int(np.count_nonzero(self.weights))


@dataclass(frozen=True)
class Station:
    """One verification station: the encoders' tilt and outer angle (deg) and the samples
    recorded there (gravity m/s², raw magnetometer µT, n × 3)."""

    name: str
    tilt_deg: float
    outer_deg: float
    g: Array
    m: Array

    def __post_init__(self) -> None:
        g, m = np.asarray(self.g, float), np.asarray(self.m, float)
        if g.ndim != 2 or g.shape[1] != 3 or m.shape != g.shape:
            raise UserInputError(f"station {self.name}: g and m must both be n × 3")
        if len(g) < MIN_STATION_SAMPLES:
            raise UserInputError(f"station {self.name}: {len(g)} sample(s); the noise of the "
                                 f"mean needs at least {MIN_STATION_SAMPLES} to estimate "
                                 "their scatter")
        object.__setattr__(self, "g", g)
        object.__setattr__(self, "m", m)


@dataclass(frozen=True)
class _Stations:
    """All stations as arrays: means (S, 3) and covariances of the means (S, 3, 3)."""

    names: tuple[str, ...]
    tilt: Array
    outer: Array
    g: Array
    m: Array
    g_cov: Array
    m_cov: Array
    n: Array

    @classmethod
    def of(cls, stations: Sequence[Station]) -> _Stations:
        if not stations:
            raise UserInputError("no stations: an uncertainty budget needs at least one")
        n = np.array([len(s.g) for s in stations], float)
        return cls(tuple(s.name for s in stations),
                   np.array([s.tilt_deg for s in stations], float),
                   np.array([s.outer_deg for s in stations], float),
                   np.array([s.g.mean(axis=0) for s in stations]),
                   np.array([s.m.mean(axis=0) for s in stations]),
                   np.array([np.cov(s.g, rowvar=False) for s in stations]) / n[:, None, None],
                   np.array([np.cov(s.m, rowvar=False) for s in stations]) / n[:, None, None],
                   n)


# --- the fit's covariance -------------------------------------------------------------------

@dataclass(frozen=True)
class FitCovariance:
    """The 12 parameters' covariance at the solution θ (K row-major, then b in µT)."""

    theta: Array
    cov: Array  # the sandwich, used by the budget
    cov_iid: Array  # s²(JᵀJ)⁻¹, for comparison
    residual_uT: float  # s: rms residual per reading, √(rᵀr / (2N − 12))
    residual_pair_cov: Array  # 2 × 2 covariance of (magnitude, dot) residuals, µT²
    samples: int
    dof: int
    condition: float  # of JᵀJ with its columns scaled to unit norm

    @property
    def K(self) -> Array:
        return unpack(self.theta)[0]

    @property
    def b(self) -> Array:
        return unpack(self.theta)[1]

    def std(self) -> Array:
        return np.sqrt(np.diag(self.cov))


def fit_covariance(data: CalibrationData, theta: ArrayLike) -> FitCovariance:
    """Σ_θ at ``theta`` from the residual Jacobian, block by block (memory O(12²)).

    Refuses (``NotCertifiable``) when the data do not determine all 12 parameters, by the
    calibration's own observability rule: a single-axis set determines 10 at most.
    """
    theta = np.asarray(theta, float)
    residuals = data.residuals()
    n = data.used
    if n <= N_PARAMS:
        raise NotCertifiable(f"{n} samples cannot determine {N_PARAMS} parameters")
    obs = assess(residuals, theta, judge_fit=False)
    if not obs.identifiable:
        raise NotCertifiable(
            f"no uncertainty budget (and so no certificate): the calibration data determine "
            f"only {obs.rank} of the {N_PARAMS} parameters — " + "; ".join(obs.unobservable)
            + " — record full-attitude data (a multi-position plan)")
    p = N_PARAMS
    mm, dd, md = np.zeros((p, p)), np.zeros((p, p)), np.zeros((p, p))
    rr = np.zeros((2, 2))
    for sl in spans(len(residuals)):
        r, J = residuals.block(theta, sl)
        k = len(r) // 2
        Jm, Jd, R = J[:k], J[k:], np.column_stack([r[:k], r[k:]])
        mm += Jm.T @ Jm
        dd += Jd.T @ Jd
        md += Jm.T @ Jd
        rr += R.T @ R
    JtJ = mm + dd
    scale = 1.0 / np.sqrt(np.diag(JtJ))
    scaled = JtJ * np.outer(scale, scale)
    condition = float(np.linalg.cond(scaled))
    if not np.isfinite(condition) or condition > 1e12:
        raise NotCertifiable(f"the residual Jacobian is singular (condition {condition:.3g}): "
                             "the data do not determine the 12 parameters")
    A = np.linalg.inv(scaled) * np.outer(scale, scale)
    dof = 2 * n - p
    s2 = float(np.trace(rr)) / dof
    pair = rr / (n - p / 2)
    meat = pair[0, 0] * mm + pair[1, 1] * dd + pair[0, 1] * (md + md.T)
    cov = A @ meat @ A
    return FitCovariance(theta, 0.5 * (cov + cov.T), s2 * A, math.sqrt(s2), pair, n, dof,
                         condition)


def lack_of_fit(fit: FitCovariance, stations: Sequence[Station], field_uT: float,
                dip_deg: float) -> tuple[float, float]:
    """(lack of fit, noise) per reading in µT: the noise σ_n the stations' scatter predicts
    for the fit's residuals, and √max(s² − σ_n², 0).

    σ_n² = tr(K S_m Kᵀ)/3 + ½·(tr S_g / 3)/|g|²·(F cos I)²: the calibrated noise along any
    direction (both residual channels), plus gravity's direction noise in the dot channel,
    with S_m, S_g the stations' pooled sample covariances.
    """
    weights = np.array([len(s.g) - 1 for s in stations], float)
    S_m = sum(w * np.cov(s.m, rowvar=False) for w, s in zip(weights, stations, strict=True))
    S_g = sum(w * np.cov(s.g, rowvar=False) for w, s in zip(weights, stations, strict=True))
    S_m, S_g = S_m / weights.sum(), S_g / weights.sum()
    g2 = float(np.mean([np.sum(s.g.mean(axis=0) ** 2) for s in stations]))
    K = fit.K
    horizontal = field_uT * math.cos(math.radians(dip_deg))
    noise2 = float(np.trace(K @ S_m @ K.T)) / 3.0 \
        + 0.5 * float(np.trace(S_g)) / 3.0 / g2 * horizontal**2
    return math.sqrt(max(fit.residual_uT**2 - noise2, 0.0)), math.sqrt(noise2)


# --- the budget -----------------------------------------------------------------------------

@dataclass(frozen=True)
class Budget:
    """Standard-uncertainty components per station, quantity and component, and U."""

    stations: tuple[str, ...]
    values: Array  # (S, 4) the station errors (the estimates), QUANTITIES order
    components: Array  # (S, 4, 5) standard uncertainties, COMPONENTS order
    reference: ReferenceUncertainty
    encoder_deg: float
    fit: FitCovariance
    lack_of_fit_uT: float  # noqa: N815 - unit suffix
    noise_uT: float  # noqa: N815 - the per-reading noise the stations' scatter shows
    coverage_factor: float = COVERAGE_FACTOR
    notes: tuple[str, ...] = ()

    @property
    def u_c(self) -> Array:
        """Combined standard uncertainty (S, 4): the components in quadrature."""
        return np.sqrt(np.sum(self.components**2, axis=-1))

    @property
    def U(self) -> Array:
        """Expanded uncertainty k·u_c (S, 4), unrounded."""
        return self.coverage_factor * self.u_c

    @property
    def U_rounded(self) -> Array:
        return np.vectorize(round_uncertainty, otypes=[float])(self.U)

    def component(self, name: str) -> Array:
        return self.components[..., COMPONENTS.index(name)]

    def maximum(self) -> dict[str, StationMaximum]:
        """Per quantity, the largest U over the stations (rounded after the maximum)."""
        out = {}
        for q, quantity in enumerate(QUANTITIES):
            expanded = self.U[:, q]
            # the first station within MAXIMUM_TIE_RTOL of the largest, not argmax: stations
            # symmetric in exact arithmetic tie, and which of them rounding makes larger
            # depends on the CPU's SIMD path
            i = int(np.flatnonzero(expanded >= expanded.max() * (1.0 - MAXIMUM_TIE_RTOL))[0])
            out[quantity] = StationMaximum(round_uncertainty(self.U[i, q]), float(self.U[i, q]),
                                           UNITS[q], self.stations[i])
        return out

    def as_mapping(self, rounded: bool = True) -> dict[tuple[str, str], float]:
        """U per (station, quantity), the quantity named as the verification's check
        without " error" ("total field", "dip", "inclination", "azimuth"); rounded to two
        significant digits unless ``rounded`` is False."""
        U = self.U_rounded if rounded else self.U
        return {(station, CHECKS[q].quantity): float(U[s, q])
                for s, station in enumerate(self.stations) for q in range(len(QUANTITIES))}

    def to_dict(self) -> dict:
        """Everything a certificate states: per station and quantity the error, each
        component, u_c and U (rounded and not), and the maxima."""
        rows = []
        for s, name in enumerate(self.stations):
            quantities = {}
            for q, quantity in enumerate(QUANTITIES):
                quantities[quantity] = {
                    "measurement": CHECKS[q].name, "unit": UNITS[q],
                    "value": float(self.values[s, q]),
                    "value_rounded": round_to_uncertainty(self.values[s, q], self.U[s, q]),
                    "components": {c: float(self.components[s, q, j])
                                   for j, c in enumerate(COMPONENTS)},
                    "u_c": float(self.u_c[s, q]), "U": float(self.U[s, q]),
                    "U_rounded": round_uncertainty(self.U[s, q]),
                    "U_text": format_uncertainty(self.U[s, q])}
            rows.append({"station": name, "quantities": quantities})
        return {
            "coverage_factor": self.coverage_factor, "coverage_probability": "about 95 %",
            "rounding": ROUNDING_RULE,
            "reference": self.reference.to_dict(), "encoder_deg": self.encoder_deg,
            "fit": {"samples": self.fit.samples, "dof": self.fit.dof,
                    "residual_uT": self.fit.residual_uT, "noise_uT": self.noise_uT,
                    "lack_of_fit_uT": self.lack_of_fit_uT, "condition": self.fit.condition},
            "stations": rows,
            "maximum": {q: m.to_dict() for q, m in self.maximum().items()},
            "notes": list(self.notes)}


@dataclass(frozen=True)
class StationMaximum:
    U: float  # rounded to two significant digits
    U_unrounded: float
    unit: str
    station: str

    def to_dict(self) -> dict:
        return {"U": self.U, "U_unrounded": self.U_unrounded, "unit": self.unit,
                "station": self.station, "U_text": format_uncertainty(self.U)}


def uncertainty_budget(data: CalibrationData, theta: ArrayLike, stations: Sequence[Station],
                       reference: ReferenceField,
                       reference_u: ReferenceUncertainty | None = None, *,
                       encoder_deg: float = ENCODER_STANDARD_UNCERTAINTY_DEG,
                       bearing_deg: float = 0.0, coverage_factor: float = COVERAGE_FACTOR,
                       fit: FitCovariance | None = None) -> Budget:
    """The budget of each station's four errors.

    ``data`` and ``theta`` are the calibration (``CalibrationData.from_result`` and
    ``pack(result.K, result.b)``), ``reference`` the stated field the fit used and the
    stations are compared with, ``reference_u`` its standard uncertainties (default: the
    WMM2025 error model, for a WMM2025 reference only), ``encoder_deg`` the encoders'
    standard uncertainty, ``bearing_deg`` the outer axis's true bearing at zero.
    """
    _check_encoder(encoder_deg)
    reference_u = reference_u or default_reference_uncertainty(reference)
    fit = fit or fit_covariance(data, theta)
    st = _Stations.of(stations)
    lof, noise = lack_of_fit(fit, stations, reference.total_uT, reference.dip_deg)
    K, b = fit.K, fit.b
    ref = (reference.total_uT, reference.dip_deg, reference.declination_deg, bearing_deg)
    B0 = (st.m - b) @ K.T
    values, J_theta, J_B, J_g = _jacobians(fit.theta, st, B0, ref)
    J_m = J_B @ K  # ∂q/∂m̄ = ∂q/∂B · K
    S = len(st.names)
    comps = np.zeros((S, len(QUANTITIES), len(COMPONENTS)))
    comps[..., 0] = np.sqrt(np.einsum("sqi,ij,sqj->sq", J_theta, fit.cov, J_theta))
    comps[..., 1] = np.sqrt(np.einsum("sqa,sab,sqb->sq", J_m, st.m_cov, J_m)
                            + np.einsum("sqa,sab,sqb->sq", J_g, st.g_cov, J_g))
    comps[..., 2] = lof * np.sqrt(np.sum(J_B**2, axis=-1))
    comps[..., 3] = np.array([0.0, 0.0, encoder_deg, encoder_deg])
    comps[..., 4] = np.array([reference_u.total_nT, reference_u.dip_deg, 0.0,
                              reference_u.declination_deg])
    return Budget(st.names, values, comps, reference_u, float(encoder_deg), fit, lof, noise,
                  float(coverage_factor), data.notes)


def _jacobians(theta: Array, st: _Stations, B0: Array, ref: tuple[float, float, float, float]
               ) -> tuple[Array, Array, Array, Array]:
    """The errors (S, 4) and their central-difference Jacobians with respect to θ
    (S, 4, 12), the calibrated mean field B (S, 4, 3) and the mean gravity (S, 4, 3), all
    in one vectorised evaluation of the station arithmetic."""
    p = len(theta)
    h_theta = _STEP_THETA * np.maximum(1.0, np.abs(theta))
    thetas = np.concatenate([theta + np.diag(h_theta), theta - np.diag(h_theta)])  # (2p, 12)
    K, b = unpack(thetas)
    B_theta = np.einsum("pij,psj->psi", K, st.m[None] - b[:, None, :])  # (2p, S, 3)
    eye = np.eye(3)
    B_pert = np.concatenate([B0 + _STEP_B_UT * eye[:, None], B0 - _STEP_B_UT * eye[:, None]])
    g_pert = np.concatenate([st.g + _STEP_G_MS2 * eye[:, None],
                             st.g - _STEP_G_MS2 * eye[:, None]])
    B_all = np.concatenate([B0[None], B_theta, B_pert, np.broadcast_to(B0, (6, *B0.shape))])
    g_all = np.concatenate([st.g[None], np.broadcast_to(st.g, (2 * p + 6, *st.g.shape)),
                            g_pert])
    q = _errors(g_all, B_all, st.tilt, st.outer, *ref)  # (1 + 2p + 12, S, 4)
    values = q[0]
    q_theta, q_B, q_g = q[1:1 + 2 * p], q[1 + 2 * p:7 + 2 * p], q[7 + 2 * p:]
    J_theta = _difference(q_theta[:p], q_theta[p:]) / (2.0 * h_theta[:, None, None])
    J_B = _difference(q_B[:3], q_B[3:]) / (2.0 * _STEP_B_UT)
    J_g = _difference(q_g[:3], q_g[3:]) / (2.0 * _STEP_G_MS2)
    return values, np.moveaxis(J_theta, 0, -1), np.moveaxis(J_B, 0, -1), \
        np.moveaxis(J_g, 0, -1)


def _errors(g: ArrayLike, B: ArrayLike, tilt: ArrayLike, outer: ArrayLike, total_uT: ArrayLike,
            dip_deg: ArrayLike, declination_deg: ArrayLike, bearing_deg: ArrayLike) -> Array:
    return station_errors(g, B, tilt, outer, total_uT, dip_deg, declination_deg,
                          bearing_deg).stacked()


def _difference(plus: Array, minus: Array) -> Array:
    """plus − minus over the last axis (QUANTITIES), the azimuth wrapped."""
    d = plus - minus
    d[..., 3] = wrap180(d[..., 3])
    return d


def _check_encoder(encoder_deg: float) -> None:
    if not (math.isfinite(encoder_deg) and encoder_deg >= 0.0):
        raise UserInputError(f"encoder uncertainty {encoder_deg!r}°: give a finite standard "
                             "uncertainty ≥ 0")


# --- the Monte Carlo ------------------------------------------------------------------------

@dataclass(frozen=True)
class MonteCarlo:
    """GUM-S1 evaluation: the station errors of every draw and their 95 % intervals."""

    stations: tuple[str, ...]
    draws: int
    seed: int
    errors: Array  # (draws, S, 4)
    low: Array  # (S, 4) 2.5 % quantile
    high: Array  # (S, 4) 97.5 % quantile
    std: Array  # (S, 4)
    runtime_s: float
    fit_runtime_s: float
    failed_fits: int  # LM reported no convergence (kept: their θ is still a fit)
    start: str

    @property
    def half_width(self) -> Array:
        """Half-width of the probabilistically symmetric 95 % interval (S, 4)."""
        return 0.5 * (self.high - self.low)

    def maximum(self) -> Array:
        """Per quantity the largest half-width over the stations (4,)."""
        return self.half_width.max(axis=0)


def monte_carlo(data: CalibrationData, theta: ArrayLike, stations: Sequence[Station],
                reference: ReferenceField, reference_u: ReferenceUncertainty | None = None, *,
                encoder_deg: float = ENCODER_STANDARD_UNCERTAINTY_DEG,
                bearing_deg: float = 0.0, draws: int = MC_DRAWS, seed: int = 0,
                start: Literal["solution", "ellipsoid"] = "solution",
                fit: FitCovariance | None = None) -> MonteCarlo:
    """GUM Supplement 1 check of ``uncertainty_budget`` (same arguments).

    Per draw, with ``numpy.random.default_rng(seed)``: noise N(0, s²) per calibrated axis
    (s the fit's residual level, mapped to raw axes by K⁻¹) added to every raw calibration
    reading, and the LM fit rerun (``lm.fit_lm`` on the same ``FieldResiduals``, started
    from the solution, or with ``start="ellipsoid"`` from the closed-form start as
    ``calibrate_lm``); then, vectorised over draws: each station's mean readings redrawn
    from its scatter, a lack-of-fit field error, the tilt and outer angle about the
    encoders' readings, and the true F, I, D about the stated reference (one draw for all
    stations: it is systematic), and the station arithmetic evaluated.  A station mean is
    drawn from N(m̄, S/n) directly: for Gaussian noise the same as redrawing its samples.

    The fit keeps the stated reference, as the lab's fit does; the drawn reference is the
    true field the errors are against.  Drawing it into the fit as well would cancel it from
    the total-field check (the fit transfers the reference's scale to K and the check
    compares with the same value): that is the check's blindness to the reference, not
    the uncertainty of the sub's error.
    """
    _check_encoder(encoder_deg)
    if start not in ("solution", "ellipsoid"):
        raise UserInputError(f"start {start!r}: choose 'solution' or 'ellipsoid'")
    if draws < 100:
        raise UserInputError(f"{draws} draws: a 95 % interval needs at least 100 (use ≥ 2000)")
    started = time.perf_counter()
    reference_u = reference_u or default_reference_uncertainty(reference)
    theta = np.asarray(theta, float)
    fit = fit or fit_covariance(data, theta)
    st = _Stations.of(stations)
    lof, _ = lack_of_fit(fit, stations, reference.total_uT, reference.dip_deg)
    rng = np.random.default_rng(seed)
    to_raw = np.linalg.inv(fit.K).T
    thetas = np.empty((draws, len(theta)))
    failed = 0
    for d in range(draws):
        m = data.m + (fit.residual_uT * rng.standard_normal(data.m.shape)) @ to_raw
        residuals = data.residuals(m)
        theta0 = theta if start == "solution" else \
            lm.start_point(data.g, m, data.field_uT, data.dip_deg)[0]
        result = lm.fit_lm(residuals, theta0)
        thetas[d] = result.theta
        failed += not result.success
    fit_runtime = time.perf_counter() - started
    S = len(st.names)
    m_bar = st.m + np.einsum("sab,dsb->dsa", _sqrtm(st.m_cov), rng.standard_normal((draws, S, 3)))
    g_bar = st.g + np.einsum("sab,dsb->dsa", _sqrtm(st.g_cov), rng.standard_normal((draws, S, 3)))
    model_error = lof * rng.standard_normal((draws, S, 3))
    tilt = st.tilt + encoder_deg * rng.standard_normal((draws, S))
    outer = st.outer + encoder_deg * rng.standard_normal((draws, S))
    z = rng.standard_normal((draws, 3, 1))
    total = reference.total_uT + reference_u.total_nT / 1000.0 * z[:, 0]
    dip = reference.dip_deg + reference_u.dip_deg * z[:, 1]
    declination = reference.declination_deg + reference_u.declination_deg * z[:, 2]
    K, b = unpack(thetas)
    B = np.einsum("dij,dsj->dsi", K, m_bar - b[:, None, :]) + model_error
    errors = _errors(g_bar, B, tilt, outer, total, dip, declination, bearing_deg)
    tail = 50.0 * (1.0 - COVERAGE_PROBABILITY)
    low, high = np.percentile(errors, [tail, 100.0 - tail], axis=0)
    return MonteCarlo(st.names, draws, seed, errors, low, high, errors.std(axis=0, ddof=1),
                      time.perf_counter() - started, fit_runtime, failed, start)


def _sqrtm(C: Array) -> Array:
    """Symmetric square roots of covariance matrices (…, 3, 3).  Eigenvalues within the
    eigensolver's rounding of zero (3·ε·λ_max: ± that for an exactly singular covariance,
    e.g. a reference without a dip uncertainty) count as zero: rooted they would be
    √ε·σ_max of noise in a direction that has none."""
    w, V = np.linalg.eigh(C)
    floor = C.shape[-1] * EPS * np.max(np.abs(w), axis=-1, keepdims=True)
    return np.einsum("...ij,...j,...kj->...ik", V, np.sqrt(np.where(w > floor, w, 0.0)), V)


# --- GUM rounding ---------------------------------------------------------------------------

ROUNDING_RULE = ("U to two significant digits, to the nearest (a 5 rounds up); the error to "
                 "the same decimal place as its U (GUM 7.2.6)")


def _rounded(u: float, digits: int) -> Decimal:
    if not math.isfinite(u) or u < 0:
        raise ValueError(f"an uncertainty is finite and ≥ 0, not {u!r}")
    if u == 0:
        return Decimal(0)
    d = Decimal(repr(float(u)))  # the decimal the reader sees, not the binary value
    exponent = d.adjusted() - (digits - 1)
    q = d.quantize(Decimal(1).scaleb(exponent), rounding=ROUND_HALF_UP)
    if q.adjusted() > d.adjusted():  # carried into a new digit: 0.0996 → 0.10, not 0.100
        q = q.quantize(Decimal(1).scaleb(exponent + 1), rounding=ROUND_HALF_UP)
    return q


def round_uncertainty(u: float, digits: int = SIGNIFICANT_DIGITS) -> float:
    """An uncertainty rounded for the certificate.

    Rule (GUM, JCGM 100:2008 §7.2.6, and ISO/IEC 17025's "at most two significant digits"):
    two significant digits, rounded to the nearest, a trailing 5 rounded up, on the decimal
    value as printed (``repr``), not its binary approximation.  So 0.0123 → 0.012,
    276.4 → 280, 0.396 → 0.40, 0.125 → 0.13, 0.0996 → 0.10.
    """
    return float(_rounded(float(u), digits))


def format_uncertainty(u: float, digits: int = SIGNIFICANT_DIGITS) -> str:
    """The rounded uncertainty as the certificate prints it, keeping significant trailing
    zeros: 0.396 → "0.40", 276.4 → "280", 0.0123 → "0.012"."""
    return format(_rounded(float(u), digits), "f")


def round_to_uncertainty(value: float, U: float, digits: int = SIGNIFICANT_DIGITS) -> float:
    """A result rounded to the decimal place of its rounded uncertainty (GUM 7.2.6)."""
    q = _rounded(float(U), digits)
    if q == 0:
        return float(value)
    return float(Decimal(repr(float(value))).quantize(Decimal(1).scaleb(q.as_tuple().exponent),
                                                      rounding=ROUND_HALF_UP))


__all__ = [
    "COMPONENTS", "COVERAGE_FACTOR", "ENCODER_STANDARD_UNCERTAINTY_DEG", "MC_DRAWS",
    "QUANTITIES", "ROUNDING_RULE", "UNITS", "WMM2025_AT_LAB", "Budget", "CalibrationData",
    "FitCovariance", "MonteCarlo", "NotCertifiable", "ReferenceUncertainty", "Station",
    "StationMaximum", "default_reference_uncertainty", "fit_covariance", "format_uncertainty",
    "lack_of_fit", "monte_carlo", "round_to_uncertainty", "round_uncertainty",
    "uncertainty_budget", "wmm2025_uncertainty",
]
