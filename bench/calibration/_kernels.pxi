# The compiled inner loops of the population searches (issue 20, item 6), included by
# _kernels_portable.pyx and _kernels_avx2.pyx: one source, built twice (setup.py), the second
# with AVX2 for the vectoriser.  kernels.py picks the build the CPU runs.
#
# The numpy code stays the reference (objective.py, search.py, optimizers/iso.py); these
# loops do the same arithmetic in C.  Compiled without -ffast-math and with
# -ffp-contract=off (no fused multiply-add), so every element-wise step is IEEE-identical
# to numpy's and both builds give bit-identical results.  Only the sums differ in order
# from numpy's (BLAS or einsum, whose order is their own): here a sum of a few terms runs
# left to right, and the sum over the samples goes into 8 interleaved partial sums (sample
# k into partial k mod 8), added in order at the end.
# Directives (no bounds checks, C division) in setup.py.

from libc.math cimport fabs, sqrt, sin, cos, isnan, M_PI
from libc.stdlib cimport malloc, free

import numpy as np

cdef enum:
    BLOCK = 512  # samples per block of the magnitude term: a multiple of 8, in L1/L2
    QUADRIC = 10  # quadric coefficients of ‖K(m − b)‖² − F² (objective.py)

cdef double TINY = 2.2250738585072014e-308  # np.finfo(float).tiny


# --- numpy's semantics for the few operations whose NaN handling matters --------------

cdef inline double np_minimum(double a, double b) noexcept nogil:
    """np.minimum: NaN if either is NaN."""
    return a if (a <= b or isnan(a)) else b


cdef inline double np_maximum(double a, double b) noexcept nogil:
    """np.maximum: NaN if either is NaN."""
    return a if (a >= b or isnan(a)) else b


cdef inline bint np_less(double a, double b) noexcept nogil:
    """a before b in numpy's sort order (NaN last)."""
    return a < b or (isnan(b) and not isnan(a))


# --- the magnitude term: Σ_k w_k |c·Φ_k| for each member ---------------------------------

cdef int absolute_sum_c(const double* coef, Py_ssize_t P, const double* phi, Py_ssize_t N,
                        const double* w, double* out) noexcept nogil:
    """``PaperObjective.absolute_sum``: ``coef`` P×10, ``phi`` the 10×N monomials (rows
    contiguous).  A block of samples at a time, every member per block (the monomials are
    read once from memory however many samples).  Returns -1 if out of memory."""
    cdef double tmp[BLOCK]
    cdef double* acc = <double*> malloc(8 * P * sizeof(double))
    cdef Py_ssize_t s0, L, L8, p, k, l
    cdef const double* c
    cdef const double* f
    cdef double* a
    cdef double s
    if acc == NULL:
        return -1
    for k in range(8 * P):
        acc[k] = 0.0
    s0 = 0
    while s0 < N:
        L = min(<Py_ssize_t> BLOCK, N - s0)
        L8 = L - L % 8
        f = phi + s0
        for p in range(P):
            c = coef + QUADRIC * p
            # one pass over the block, left to right over the ten monomials
            for k in range(L):
                tmp[k] = (c[0] * f[k] + c[1] * f[N + k] + c[2] * f[2 * N + k]
                          + c[3] * f[3 * N + k] + c[4] * f[4 * N + k] + c[5] * f[5 * N + k]
                          + c[6] * f[6 * N + k] + c[7] * f[7 * N + k] + c[8] * f[8 * N + k]
                          + c[9] * f[9 * N + k])
            a = acc + 8 * p
            for k in range(0, L8, 8):
                for l in range(8):
                    a[l] += w[s0 + k + l] * fabs(tmp[k + l])
            for l in range(L - L8):  # only the last block has a remainder
                a[l] += w[s0 + L8 + l] * fabs(tmp[L8 + l])
        s0 += L
    for p in range(P):
        a = acc + 8 * p
        s = a[0]
        for l in range(1, 8):
            s += a[l]
        out[p] = s
    free(acc)
    return 0


# --- PaperObjective.__call__ --------------------------------------------------------------

def paper_objective(const double[:, ::1] pop, const double[:, ::1] phi_t,
                    const double[::1] weights, const double[:, ::1] root,
                    const double[::1] psi_mean, double dot_ref, double field_sq,
                    double penalty_scale, double[:, ::1] coef, double[::1] out):
    """``PaperObjective.__call__`` for θ (P×12) into ``out``; ``coef`` (P×10) a buffer.
    ``penalty_scale`` 0: no penalty term."""
    cdef Py_ssize_t P = pop.shape[0], cols = root.shape[1], p, i, j, c
    cdef double K[9]
    cdef double Kb[3]
    cdef double d[12]
    cdef double s, mean_sq, offset
    cdef int status
    if pop.shape[1] != 12 or root.shape[0] != 12 or psi_mean.shape[0] != 12:
        raise ValueError("paper_objective takes 12 parameters")
    if coef.shape[0] < P or out.shape[0] < P or weights.shape[0] != phi_t.shape[1]:
        raise ValueError("paper_objective: shapes do not match")
    with nogil:
        for p in range(P):
            for i in range(9):
                K[i] = pop[p, i]
            for i in range(3):  # Kb = K b
                Kb[i] = K[3 * i] * pop[p, 9] + K[3 * i + 1] * pop[p, 10] + K[3 * i + 2] * pop[p, 11]
            # (KᵀK)_ab for ab = 00 11 22 01 02 12 (``_QUADRIC_INDEX``)
            coef[p, 0] = K[0] * K[0] + K[3] * K[3] + K[6] * K[6]
            coef[p, 1] = K[1] * K[1] + K[4] * K[4] + K[7] * K[7]
            coef[p, 2] = K[2] * K[2] + K[5] * K[5] + K[8] * K[8]
            coef[p, 3] = K[0] * K[1] + K[3] * K[4] + K[6] * K[7]
            coef[p, 4] = K[0] * K[2] + K[3] * K[5] + K[6] * K[8]
            coef[p, 5] = K[1] * K[2] + K[4] * K[5] + K[7] * K[8]
            for j in range(3):  # −2 KᵀKb
                coef[p, 6 + j] = (K[j] * Kb[0] + K[3 + j] * Kb[1] + K[6 + j] * Kb[2]) * -2.0
            coef[p, 9] = Kb[0] * Kb[0] + Kb[1] * Kb[1] + Kb[2] * Kb[2]
            coef[p, 9] -= field_sq
        status = absolute_sum_c(&coef[0, 0], P, &phi_t[0, 0], phi_t.shape[1], &weights[0],
                                &out[0])
        if penalty_scale != 0.0 and status == 0:
            for p in range(P):
                for i in range(9):
                    d[i] = pop[p, i]
                for i in range(3):
                    d[9 + i] = -(pop[p, 3 * i] * pop[p, 9] + pop[p, 3 * i + 1] * pop[p, 10]
                                 + pop[p, 3 * i + 2] * pop[p, 11])
                mean_sq = 0.0
                for c in range(cols):  # ‖d Rᵀ‖²
                    s = d[0] * root[0, c]
                    for i in range(1, 12):
                        s += d[i] * root[i, c]
                    mean_sq += s * s
                offset = d[0] * psi_mean[0]
                for i in range(1, 12):
                    offset += d[i] * psi_mean[i]
                offset -= dot_ref
                mean_sq += offset * offset
                out[p] += sqrt(mean_sq) * penalty_scale
    if status:
        raise MemoryError()


# --- PolarObjective.__call__ (search.py) --------------------------------------------------

cdef void polar_parts_c(const double* z, double* A, double* P) noexcept nogil:
    """``search.polar_parts`` for one member: A = R(ω)P, P = I + S (row-major 3×3)."""
    cdef double k[3]
    cdef double R[9]
    cdef double length, theta, s, c, omc
    cdef int i, j
    length = z[0] * z[0] + z[1] * z[1] + z[2] * z[2]
    length = sqrt(length)
    length = np_maximum(length, TINY)
    for i in range(3):
        k[i] = z[i] / length
    theta = np_maximum(np_maximum(fabs(z[0]), fabs(z[1])), fabs(z[2]))
    theta = M_PI * theta
    s = sin(theta)
    c = cos(theta)
    omc = 1.0 - c
    for i in range(3):  # Rodrigues: (1 − cos θ)kkᵀ + sin θ[k]× + cos θ I
        for j in range(3):
            R[3 * i + j] = k[i] * k[j] * omc
    R[7] += k[0] * s
    R[5] += -k[0] * s
    R[2] += k[1] * s
    R[6] += -k[1] * s
    R[3] += k[2] * s
    R[1] += -k[2] * s
    R[0] += c
    R[4] += c
    R[8] += c
    P[0] = z[3] + 1.0  # S = (Sxx, Syy, Szz, Sxy, Sxz, Syz)
    P[4] = z[4] + 1.0
    P[8] = z[5] + 1.0
    P[1] = z[6]
    P[3] = z[6]
    P[2] = z[7]
    P[6] = z[7]
    P[5] = z[8]
    P[7] = z[8]
    for i in range(3):
        for j in range(3):
            A[3 * i + j] = R[3 * i] * P[j] + R[3 * i + 1] * P[3 + j] + R[3 * i + 2] * P[6 + j]


def polar_parts(const double[:, ::1] z, double[:, ::1] A, double[:, ::1] P):
    """``search.polar_parts`` (vec A and vec P, P×9 each): for the tests."""
    cdef Py_ssize_t p
    if z.shape[1] != 12 or A.shape[1] != 9 or P.shape[1] != 9:
        raise ValueError("polar_parts takes 12 coordinates")
    with nogil:
        for p in range(z.shape[0]):
            polar_parts_c(&z[p, 0], &A[p, 0], &P[p, 0])


def polar_objective(const double[:, ::1] z, const double[:, ::1] phi_t,
                    const double[::1] weights, const double[:, ::1] penalty, double dot_ref,
                    double field_sq, double penalty_scale, double[:, ::1] coef,
                    double[::1] rms, double[::1] out):
    """``PolarObjective.__call__`` for z (P×12) into ``out``; ``penalty`` is its 12×13
    matrix (the sign of Aβ folded in, the last column ψ̄); ``coef`` (P×10) and ``rms``
    (P) are buffers.  ``penalty_scale`` 0: no penalty term."""
    cdef Py_ssize_t n = z.shape[0], cols = penalty.shape[1], p, i, j, c
    cdef double A[9]
    cdef double Pm[9]
    cdef double P2[9]
    cdef double P2b[3]
    cdef double d[12]
    cdef const double* beta
    cdef double s, total
    cdef int status
    if z.shape[1] != 12 or penalty.shape[0] != 12:
        raise ValueError("polar_objective takes 12 coordinates")
    if (coef.shape[0] < n or rms.shape[0] < n or out.shape[0] < n
            or weights.shape[0] != phi_t.shape[1]):
        raise ValueError("polar_objective: shapes do not match")
    with nogil:
        for p in range(n):
            polar_parts_c(&z[p, 0], A, Pm)
            beta = &z[p, 9]
            for i in range(3):
                for j in range(3):
                    P2[3 * i + j] = (Pm[3 * i] * Pm[j] + Pm[3 * i + 1] * Pm[3 + j]
                                     + Pm[3 * i + 2] * Pm[6 + j])
            for i in range(3):
                P2b[i] = P2[3 * i] * beta[0] + P2[3 * i + 1] * beta[1] + P2[3 * i + 2] * beta[2]
            coef[p, 0] = P2[0]  # the mapping of (vec P², P²β, βᵀP²β, 1) to the quadric
            coef[p, 1] = P2[4]
            coef[p, 2] = P2[8]
            coef[p, 3] = P2[1]
            coef[p, 4] = P2[2]
            coef[p, 5] = P2[5]
            for i in range(3):
                coef[p, 6 + i] = -2.0 * P2b[i]
            coef[p, 9] = beta[0] * P2b[0] + beta[1] * P2b[1] + beta[2] * P2b[2]
            coef[p, 9] -= field_sq
            if penalty_scale == 0.0:
                continue
            for i in range(9):  # d = (vec A, Aβ)
                d[i] = A[i]
            for i in range(3):
                d[9 + i] = A[3 * i] * beta[0] + A[3 * i + 1] * beta[1] + A[3 * i + 2] * beta[2]
            total = 0.0
            for c in range(cols):
                s = d[0] * penalty[0, c]
                for i in range(1, 12):
                    s += d[i] * penalty[i, c]
                if c == cols - 1:
                    s -= dot_ref
                total += s * s
            rms[p] = penalty_scale * sqrt(total)
        status = absolute_sum_c(&coef[0, 0], n, &phi_t[0, 0], phi_t.shape[1], &weights[0],
                                &out[0])
        if penalty_scale != 0.0:
            for p in range(n):
                out[p] += rms[p]
    if status:
        raise MemoryError()


# --- ISO's iteration (optimizers/iso.py) --------------------------------------------------

cdef class ISOStep:
    """One ISO iteration in two halves around the objective: ``propose(k)`` writes the
    candidates into ``practice`` (experts and intensity, eqs. 13–15; crossover, eqs. 16–17;
    practice, eq. 9; clipped to the box), ``accept(k, fc)`` keeps the better of member and
    candidate and writes ``history[k]``.  Every random number comes from ``iso._draw``
    (numpy's generator, drawn up front), so the stream is the numpy loop's."""

    cdef double[:, ::1] x, practice, cand, lo, hi
    cdef double[::1] fx, norm_sq, history
    cdef const unsigned char[:, ::1] explore
    cdef const double[:, ::1] signed_r, expert_u, shift, lb_m, span_m
    cdef const Py_ssize_t[:, ::1] partner, flat_m, flat_mn
    cdef const double[:, :, ::1] gain, coef_mn, scale, offset
    cdef Py_ssize_t[::1] order, experts
    cdef double cap, floor
    cdef Py_ssize_t n, dim

    def __init__(self, double[:, ::1] x, double[::1] fx, double[:, ::1] practice,
                 double[:, ::1] lo, double[:, ::1] hi, double[::1] norm_sq,
                 double[::1] history, draws, double cap, double floor):
        self.x, self.fx, self.practice = x, fx, practice
        self.lo, self.hi, self.norm_sq, self.history = lo, hi, norm_sq, history
        self.n, self.dim = x.shape[0], x.shape[1]
        self.cand = practice.copy()
        c = np.ascontiguousarray  # some draws are strided views of one T×N×12 draw
        self.explore = c(draws.explore[:, :, 0]).view(np.uint8)
        self.signed_r, self.expert_u = c(draws.signed_r), c(draws.expert_u)
        self.partner, self.gain = c(draws.partner), c(draws.horizontal_gain)
        self.flat_m, self.flat_mn = c(draws.flat_m), c(draws.flat_mn)
        self.coef_mn, self.shift = c(draws.coef_mn), c(draws.shift)
        self.lb_m, self.span_m = c(draws.lb_m), c(draws.span_m)
        self.scale, self.offset = c(draws.practice_scale), c(draws.practice_shift)
        self.order = np.empty(self.n, np.intp)
        self.experts = np.empty(self.n, np.intp)
        self.cap, self.floor = cap, floor
        if (lo.shape[0] != self.n or hi.shape[0] != self.n or practice.shape[0] != self.n
                or norm_sq.shape[0] != self.dim or fx.shape[0] != self.n):
            raise ValueError("ISOStep: shapes do not match")

    cdef Py_ssize_t _experts(self, Py_ssize_t k) noexcept nogil:
        """``base.experts_and_best``: a stable sort (NaN last), then for each member a
        random one among those strictly better; returns the best's index."""
        cdef Py_ssize_t n = self.n, i, j, key, count
        cdef double u
        for i in range(n):
            key = i
            j = i
            while j > 0 and np_less(self.fx[key], self.fx[self.order[j - 1]]):
                self.order[j] = self.order[j - 1]
                j -= 1
            self.order[j] = key
        for i in range(n):
            count = 0
            for j in range(n):
                if np_less(self.fx[j], self.fx[i]):
                    count += 1
            u = self.expert_u[k, i] * <double> count
            self.experts[i] = self.order[<Py_ssize_t> u]
        return self.order[0]

    def propose(self, Py_ssize_t k):
        cdef Py_ssize_t n = self.n, dim = self.dim, i, d, best, e, q, m, mm, nn
        cdef double s_sq, dist_sq, diff, intensity, blended, v
        with nogil:
            best = self._experts(k)
            for i in range(n):
                q = (i + 1) % n  # X_{i+1} for S_i, E_prey for D_i
                s_sq = 0.0
                dist_sq = 0.0
                for d in range(dim):
                    diff = self.x[q, d] - self.x[i, d]
                    s_sq += diff * diff * self.norm_sq[d]
                    diff = self.x[best, d] - self.x[i, d]
                    dist_sq += diff * diff * self.norm_sq[d]
                dist_sq = np_maximum(dist_sq, self.floor)
                intensity = self.signed_r[k, i] * s_sq
                intensity = intensity / dist_sq
                intensity = np_maximum(np_minimum(intensity, self.cap), -self.cap)
                e = self.experts[i]
                q = self.partner[k, i]
                for d in range(dim):  # exploration, then horizontal crossover (eq. 16)
                    v = self.x[e, d] + intensity * self.x[best, d]
                    v = v - self.x[q, d]
                    v = v * self.gain[k, i, d]
                    self.cand[i, d] = v + self.x[q, d]
                # vertical crossover (eq. 17): dimension m of row i blended with n
                mm = self.flat_mn[k, i] - i * dim
                nn = self.flat_mn[k, n + i] - i * dim
                blended = (self.cand[i, mm] * self.coef_mn[k, 0, i]
                           + self.cand[i, nn] * self.coef_mn[k, 1, i])
                blended = blended + self.shift[k, i]
                blended = np_minimum(np_maximum(blended, 0.0), 1.0)
                blended = blended * self.span_m[k, i]
                m = self.flat_m[k, i] - i * dim
                self.cand[i, m] = self.lb_m[k, i] + blended
                for d in range(dim):  # practice (eq. 9) unless exploring; the box
                    if self.explore[k, i]:
                        v = self.cand[i, d]
                    else:
                        v = self.x[i, d] * self.scale[k, i, d]
                        v = v + self.offset[k, i, d]
                    v = np_maximum(v, self.lo[i, d])
                    self.practice[i, d] = np_minimum(v, self.hi[i, d])

    def accept(self, Py_ssize_t k, const double[::1] fc):
        """Greedy selection (members move only to a better candidate) and history[k]."""
        cdef Py_ssize_t n = self.n, i, d, best = 0
        if fc.shape[0] != n:
            raise ValueError("ISOStep.accept: one value per member")
        with nogil:
            for i in range(n):
                if fc[i] < self.fx[i]:
                    for d in range(self.dim):
                        self.x[i, d] = self.practice[i, d]
                self.fx[i] = np_minimum(self.fx[i], fc[i])
            for i in range(1, n):  # np.argmin: the first NaN, else the first minimum
                if isnan(self.fx[best]):
                    break
                if isnan(self.fx[i]) or self.fx[i] < self.fx[best]:
                    best = i
            self.history[k] = self.fx[best]
