"""Discrete dynamic movement primitives: learning from one demonstration, rollout with coupling.

Transformation system (Ijspeert et al. 2013, "Dynamical Movement Primitives: Learning Attractor
Models for Motor Behaviors", eq. 2.1, in the form of Hoffmann/Pastor et al. 2009 that the
original system's DMP server, Niekum's ``dmp`` package, integrates)::

    τ² ÿ = K (g − y) − D τ ẏ − K ((g − y₀) − (g_d − y₀,d)) x γ(x) + K γ(x) Σᵢ ψᵢ(x) wᵢ / Σᵢ ψᵢ(x) + τ² c
    τ ẋ  = −α_x x,   x(0) = 1,   α_x = −ln(phase_end)

with normalised Gaussians ψᵢ = exp(−hᵢ (x − cᵢ)²), ``g_d − y₀,d`` the demo's own goal offset
(the weights learn only what the spring-damper alone does not reproduce, which is zero where
the demo rests; a new start or goal enters through the Pastor term) and γ the gate of
:func:`gate` in place of Ijspeert's factor x.

``c`` is a coupling acceleration (m/s² for positions) such as the obstacle field of
:mod:`services.planner.potential_field`. The forcing term is not multiplied by ``(g − y₀)`` as in
Ijspeert's eq. 2.2: that factor makes learning ill-conditioned in any coordinate where a demo
starts and ends at the same value (the height of a pick-and-place), and the ``−K (g − y₀) x``
term gives the same invariance to a new start and goal. The original's Fourier basis
``cos(π j x)`` is available as ``basis="fourier"`` (fitted by ridge regression instead of
locally weighted regression, since its features are global).

Orientation: a unit-quaternion DMP (Ude et al. 2014, "Orientation in Cartesian space dynamic
movement primitives") in the corrected form of Koutras & Doulgeri 2020 ("A correct formulation
for the orientation dynamic movement primitives for robot control in the Cartesian space"): the
same linear system above acts on ``e = log(q ⊗ ḡ)``, the rotation vector from the goal, and
``q = exp(e) ⊗ g``. No Euler angles anywhere (the original's bug 3).

Integration is exact for a piecewise-linear forcing term (first-order hold of the 2×2 linear
system per coordinate), so the output step ``dt`` is not an integration error source. Without
coupling the rollout is a linear recurrence evaluated by ``scipy.signal.lfilter`` (vectorised;
the Cartesian DMP integrates its 3 position and 3 orientation coordinates as one 6-D system).
Two kinds of coupling:

* a stepped coupling (:class:`Coupling`, e.g. the thesis's field), which depends on the state:
  only the steps where it is active run in a scalar Python loop, on the deviation from the
  uncoupled rollout;
* a planned one (:class:`DetourField`, the default clearance field): because the system is
  linear, a coupling c = δ̈ + (D/τ) δ̇ + (K/τ²) δ moves the rollout by exactly δ, so a field
  that designs the displacements δ from the uncoupled rollout is applied by adding them, for
  several candidates at once (:meth:`CartesianDMP.rollouts`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from collections.abc import Sequence
from typing import Protocol

import numpy as np
import scipy.linalg
import scipy.ndimage
import scipy.sparse
import scipy.signal

from services.common.transforms import quat_conjugate, quat_exp, quat_multiply, quat_normalize

BASES = ("gaussian", "fourier")


@dataclass(frozen=True)
class DMPParams:
    """Shape and dynamics of a DMP; defaults are the original system's (original-system.md).

    Attributes
    ----------
    stiffness : K, 1/s² after division by τ² (original: 100).
    damping : D; ``None`` gives the critically damped 2·√K (original: 20).
    n_basis : least number of basis functions per coordinate (original: 50).
    bases_per_s : basis functions per second of demo when that gives more (25: within 1 mm
        on the real 10–22 s demos; 50 bases over 16 s leave 2 cm errors).
    basis : ``"gaussian"`` (Ijspeert 2013, the thesis text) or ``"fourier"`` (the original code).
    phase_end : value of the phase x at t = τ; sets α_x = −ln(phase_end).
    ridge : Tikhonov regulariser of the regression (dimensionless, relative to the data).
    sample_dt_s : the demo is resampled to this uniform step before learning.
    smoothing_window_s : Savitzky–Golay window applied after resampling (0 disables); 0.15 s
        keeps the forcing term from learning encoder noise (τ² ÿ amplifies it on long demos).
    """

    stiffness: float = 100.0
    damping: float | None = None
    n_basis: int = 50
    bases_per_s: float = 25.0
    basis: str = "gaussian"
    phase_end: float = 0.01
    ridge: float = 1e-10
    sample_dt_s: float = 0.01
    smoothing_window_s: float = 0.15

    def __post_init__(self) -> None:
        if not (math.isfinite(self.stiffness) and self.stiffness > 0.0):
            raise ValueError(f"stiffness must be finite and > 0, got {self.stiffness}")
        if self.damping is not None and not (math.isfinite(self.damping) and self.damping > 0.0):
            raise ValueError(f"damping must be finite and > 0, got {self.damping}")
        if int(self.n_basis) != self.n_basis or self.n_basis < 2:
            raise ValueError(f"n_basis must be an integer >= 2, got {self.n_basis}")
        if self.basis not in BASES:
            raise ValueError(f"basis must be one of {BASES}, got {self.basis!r}")
        if not 0.0 < self.phase_end < 1.0:
            raise ValueError(f"phase_end must lie in (0, 1), got {self.phase_end}")
        for name in ("bases_per_s", "ridge", "smoothing_window_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if not (math.isfinite(self.sample_dt_s) and self.sample_dt_s > 0.0):
            raise ValueError(f"sample_dt_s must be finite and > 0, got {self.sample_dt_s}")

    @property
    def damping_value(self) -> float:
        return 2.0 * math.sqrt(self.stiffness) if self.damping is None else float(self.damping)

    @property
    def alpha_x(self) -> float:
        return -math.log(self.phase_end)


class Coupling(Protocol):
    """A coupling term of a 3-D DMP, bound to one rollout's time grid.

    ``acceleration(x, v, step)`` gets the position (3 floats, m) and velocity (3 floats, m/s) at
    grid step ``step`` and returns the added acceleration (3 floats, m/s²), or ``None`` where it
    is exactly zero. ``active(steps, positions, velocities)`` tells, vectorised over (M,) steps
    and (M, 3) positions and velocities, where it may be non-zero; the rollout only runs the
    scalar loop there. An
    optional ``hold_steps`` attribute (int, default 1) lets the rollout evaluate the coupling
    every that many steps and hold it in between.
    """

    def acceleration(self, x: list, v: list, step: int) -> tuple[float, float, float] | None: ...

    def active(self, steps: np.ndarray, positions: np.ndarray, velocities: np.ndarray) -> np.ndarray: ...


class CouplingField(Protocol):
    """Something that builds a :class:`Coupling` for a Cartesian rollout's grid and orientations.

    ``bind(times_s (N,), quaternions (N, 4))`` → Coupling; the TCP orientation is known before the
    position is integrated because the coupling only acts on the position.
    """

    def bind(self, times_s: np.ndarray, quaternions: np.ndarray) -> Coupling: ...


class DetourField(Protocol):
    """Something that plans detours of a Cartesian rollout from its free (uncoupled) path.

    ``detours(times_s (N,), positions (N, 3), quaternions (N, 4))`` returns a sized object of
    K candidates, best first, whose ``candidate(k)`` gives the displacement (N, 3) m and its
    velocity (N, 3) m/s (see :class:`services.planner.potential_field.Detours`). Because the
    transformation system is linear, adding δ(t) to the free rollout is exactly the rollout
    coupled with ``c = δ̈ + (D/τ) δ̇ + (K/τ²) δ``: a detour is a coupling term computed ahead.
    """

    def detours(self, times_s: np.ndarray, positions: np.ndarray, quaternions: np.ndarray): ...


@dataclass(frozen=True)
class Rollout:
    """A DMP rollout on a uniform grid.

    Attributes
    ----------
    times_s : (N,) from 0, step dt.
    positions : (N, D).
    velocities : (N, D) per second.
    converged : True when the last sample lies within the goal tolerance.
    """

    times_s: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    converged: bool


@dataclass(frozen=True)
class CartesianRollout:
    """A Cartesian DMP rollout: TCP poses ``[x, y, z, qx, qy, qz, qw]`` on a uniform grid.

    Attributes
    ----------
    times_s : (N,) from 0.
    poses : (N, 7).
    linear_velocities_m_s : (N, 3).
    converged : True when position and orientation end within their goal tolerances.
    """

    times_s: np.ndarray
    poses: np.ndarray
    linear_velocities_m_s: np.ndarray
    converged: bool


# ---------------------------------------------------------------------------------------------
# Basis functions and the canonical system

# Gaussians further than this many neighbour spacings contribute < 2^(-4·9) relative: skipped.
_BAND = 3


def phase(times_s: np.ndarray, tau_s: float, params: DMPParams) -> np.ndarray:
    """Canonical system x(t) = exp(−α_x t / τ), (N,) → (N,)."""
    return np.exp(-params.alpha_x * np.asarray(times_s, dtype=float) / tau_s)


def basis_count(tau_s: float, params: DMPParams) -> int:
    """Number of basis functions for a demo of duration tau_s."""
    return max(params.n_basis, int(math.ceil(params.bases_per_s * tau_s)))


@functools.lru_cache(maxsize=16)
def _cached_design(x_bytes: bytes, n_basis: int, alpha_x: float) -> tuple[scipy.sparse.csr_array, np.ndarray]:
    """The band of :func:`_gaussian_band` as a sparse (N, B) matrix Ψ, and its column sums
    Σₙ ψᵢ(xₙ) (B,): the forcing term is one product Ψ w and the locally weighted regression's
    numerators one product Ψᵀ f. Cached by the phases' values (the planner learns and rolls
    out on the same grids request after request); shared, so not to be modified."""
    x = np.frombuffer(x_bytes, dtype=float)
    index, psi = _gaussian_band(x, n_basis, alpha_x)
    # Row n holds its band as it is (the clipped duplicates carry ψ = 0; products sum them).
    band = index.shape[1]
    design = scipy.sparse.csr_array((psi.ravel(), index.ravel(), np.arange(0, band * len(x) + 1, band)),
                                    shape=(len(x), n_basis))
    den = np.bincount(index.ravel(), weights=psi.ravel(), minlength=n_basis)
    den.setflags(write=False)
    return design, den


def _gaussian_band(x: np.ndarray, n_basis: int, alpha_x: float) -> tuple[np.ndarray, np.ndarray]:
    """Normalised Gaussian activations of the bases near each phase x (N,).

    Centres cᵢ = exp(−α_x i/(B−1)) are evenly spaced in time over [0, τ]; neighbours cross at
    half height (hᵢ = 4 ln 2 / (cᵢ − cᵢ₊₁)²). Only the 2·_BAND + 1 bases nearest in time are
    evaluated.

    Returns
    -------
    index : (N, 2·_BAND + 1) int basis indices, clipped to [0, B−1].
    weight : (N, 2·_BAND + 1) ψᵢ/Σψ, zero where an index was clipped.
    """
    c, h = _gaussian_centres(n_basis, alpha_x)
    u = -np.log(np.maximum(x, 1e-300)) / alpha_x * (n_basis - 1)
    nearest = np.clip(np.rint(u).astype(int), 0, n_basis - 1)
    raw = nearest[:, None] + np.arange(-_BAND, _BAND + 1)
    index = np.clip(raw, 0, n_basis - 1)
    psi = np.exp(-h[index] * (x[:, None] - c[index]) ** 2) * (raw == index)
    return index, psi / np.maximum(psi.sum(axis=1, keepdims=True), 1e-300)


@functools.lru_cache(maxsize=64)
def _gaussian_centres(n_basis: int, alpha_x: float) -> tuple[np.ndarray, np.ndarray]:
    """Centres cᵢ (B,) and widths hᵢ (B,) of the Gaussian bases (see _gaussian_band); cached,
    so read-only."""
    c = np.exp(-alpha_x * np.arange(n_basis) / (n_basis - 1))
    spacing = -np.diff(c)
    h = 4.0 * math.log(2.0) / np.append(spacing, spacing[-1]) ** 2
    for a in (c, h):
        a.setflags(write=False)
    return c, h


def gate(x: np.ndarray, params: DMPParams) -> np.ndarray:
    """Factor that switches the forcing term off after the demo's duration: (N,) → (N,).

    1 while x ≥ phase_end (t ≤ τ), then (x / phase_end)⁴, i.e. exp(−4 α_x (t − τ)/τ). Ijspeert's
    factor x would do the same job but makes the regression divide by x ≈ phase_end near the end
    of the demo: on the real 16 s recordings that turned encoder noise into orientation weights
    of 5 rad that kicked the rollout by 0.5° after τ. A gate that stays 1 over the demo (as in
    Kulvicius et al. 2012, "Joining movement sequences") keeps every basis at unit gain.
    """
    return np.minimum(np.asarray(x, dtype=float) / params.phase_end, 1.0) ** 4


def forcing(x: np.ndarray, weights: np.ndarray, params: DMPParams) -> np.ndarray:
    """Learned forcing term at phases x (N,) for weights (B, D) → (N, D), gate included."""
    x = np.asarray(x, dtype=float)
    n_basis = weights.shape[0]
    if params.basis == "gaussian":
        x = np.ascontiguousarray(x, dtype=float)
        design, _ = _cached_design(x.tobytes(), n_basis, params.alpha_x)
        return (design @ weights) * gate(x, params)[:, None]
    return (_fourier_features(x, n_basis) * gate(x, params)[:, None]) @ weights


def _fourier_features(x: np.ndarray, n_basis: int) -> np.ndarray:
    # The original code's basis cos(π j x).
    return np.cos(np.pi * np.arange(n_basis) * x[:, None])


def _fit(x: np.ndarray, target: np.ndarray, n_basis: int, params: DMPParams) -> np.ndarray:
    """Weights (B, D) with forcing(x, w) ≈ target (N, D) over the demo (gate = 1 there)."""
    if params.basis == "gaussian":
        # Locally weighted regression (Ijspeert 2013 eq. 2.14): per basis i, the ψᵢ-weighted fit
        # of target ≈ wᵢ; the normalised activations blend these local fits.
        x = np.ascontiguousarray(x, dtype=float)
        design, den = _cached_design(x.tobytes(), n_basis, params.alpha_x)
        return (design.T @ target) / (den + params.ridge * max(float(den.max()), 1e-300))[:, None]
    phi = _fourier_features(x, n_basis)
    gram = phi.T @ phi
    gram[np.diag_indices_from(gram)] += params.ridge * max(float(np.trace(gram)), 1e-300)
    return np.linalg.solve(gram, phi.T @ target)


def _resample(times_s: np.ndarray, values: np.ndarray, params: DMPParams) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Demo on a uniform grid of step sample_dt_s, smoothed, with its first two derivatives.

    Recorded time stamps jitter (7.7–16 ms steps at a nominal 8 ms in the real demos), which
    makes finite-difference accelerations noisy: the demo is interpolated onto a uniform grid
    and smoothed by a cubic Savitzky–Golay filter. Each end is extended at its mean velocity
    before filtering and differentiating, so the derivatives at the ends carry no edge spikes
    into the first and last basis (a demo at rest gets zero end velocity).

    Returns
    -------
    grid (n,), positions (n, D), velocities (n, D), accelerations (n, D).
    """
    t = times_s - times_s[0]
    n = max(3, int(round(t[-1] / params.sample_dt_s)) + 1)
    grid = np.linspace(0.0, t[-1], n)
    step = grid[1] - grid[0]
    # Linear interpolation of every column at once (t increases strictly).
    right = np.clip(np.searchsorted(t, grid, side="right"), 1, len(t) - 1)
    share = ((grid - t[right - 1]) / (t[right] - t[right - 1]))[:, None]
    out = values[right - 1] + share * (values[right] - values[right - 1])
    window = max(3, int(round(params.smoothing_window_s / step)) | 1)
    pad = window + 2
    # Continue each end at its mean velocity over the last window (zero for a demo at rest).
    k = min(window, n - 1)
    ramp = np.arange(1, pad + 1)[:, None] * step
    v_start = (out[k] - out[0]) / (k * step)
    v_end = (out[-1] - out[-1 - k]) / (k * step)
    padded = np.concatenate([out[0] - ramp[::-1] * v_start, out, out[-1] + ramp * v_end])
    if window >= 5:   # scipy's savgol_filter, with its coefficients computed once per window
        padded = scipy.ndimage.convolve1d(padded, _savgol_cubic(window), axis=0, mode="nearest")
    # np.gradient's central differences, only where the inner samples need them (the padding
    # keeps its one-sided ends away): vel at padded index i + 1, acc at i + 2.
    vel = (padded[2:] - padded[:-2]) / (2.0 * step)
    acc = (vel[2:] - vel[:-2]) / (2.0 * step)
    return grid, padded[pad:pad + n], vel[pad - 1:pad - 1 + n], acc[pad - 2:pad - 2 + n]


@functools.lru_cache(maxsize=64)
def _savgol_cubic(window: int) -> np.ndarray:
    """Savitzky–Golay smoothing coefficients of a cubic over ``window`` samples."""
    return scipy.signal.savgol_coeffs(window, 3)


# ---------------------------------------------------------------------------------------------
# Exact discretisation of the transformation system


@dataclass(frozen=True)
class _Discrete:
    """s_{k+1} = Φ s_k + Γa a_k + Γb a_{k+1} (+ Γc c_k) for s = (y − g, ẏ), a = input acceleration."""

    phi: np.ndarray      # (2, 2)
    gamma_a: np.ndarray  # (2,) weight of the input at the step start (first-order hold)
    gamma_b: np.ndarray  # (2,) weight of the input at the step end
    gamma_c: np.ndarray  # (2,) zero-order-hold weight of a coupling held over the step
    # The recurrence as filters of the input a: common denominator (3,) and the numerators
    # (3,) of the position and the velocity, the first-order hold included (see _respond).
    denominator: np.ndarray
    hold_pos: np.ndarray
    hold_vel: np.ndarray


@functools.lru_cache(maxsize=256)
def _discretise(stiffness: float, damping: float, tau_s: float, dt_s: float) -> _Discrete:
    a = np.array([[0.0, 1.0], [-stiffness / tau_s**2, -damping / tau_s]])
    m = np.zeros((4, 4))
    m[:2, :2] = a
    m[1, 2] = 1.0          # input a(t) = a_k + (a_{k+1} - a_k) σ / dt
    m[2, 3] = 1.0 / dt_s
    e = scipy.linalg.expm(m * dt_s)
    phi, g0, g1 = e[:2, :2], e[:2, 2], e[:2, 3]
    ga, gb = g0 - g1, g1
    p = phi
    # (I − Φ z⁻¹)⁻¹ = adj / det, applied to the hold Γb + Γa z⁻¹.
    denominator = np.array([1.0, -(p[0, 0] + p[1, 1]), p[0, 0] * p[1, 1] - p[0, 1] * p[1, 0]])
    hold_pos = np.convolve([1.0, -p[1, 1]], [gb[0], ga[0]]) + np.convolve([0.0, p[0, 1]], [gb[1], ga[1]])
    hold_vel = np.convolve([0.0, p[1, 0]], [gb[0], ga[0]]) + np.convolve([1.0, -p[0, 0]], [gb[1], ga[1]])
    return _Discrete(phi=phi, gamma_a=ga, gamma_b=gb, gamma_c=g0, denominator=denominator, hold_pos=hold_pos,
                     hold_vel=hold_vel)


def _propagate(disc: _Discrete, s0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """States s_k of s_{k+1} = Φ s_k + inputs_k from s_0: (2, D), (n, 2, D) → (n + 1, 2, D).

    The recurrence with the initial state fed in as the first input is a 2-pole IIR filter.
    """
    p = disc.phi
    r = np.concatenate([s0[None], inputs], axis=0)
    den = [1.0, -(p[0, 0] + p[1, 1]), p[0, 0] * p[1, 1] - p[0, 1] * p[1, 0]]
    lf = scipy.signal.lfilter
    pos = lf([1.0, -p[1, 1]], den, r[:, 0], axis=0) + lf([0.0, p[0, 1]], den, r[:, 1], axis=0)
    vel = lf([0.0, p[1, 0]], den, r[:, 0], axis=0) + lf([1.0, -p[0, 0]], den, r[:, 1], axis=0)
    return np.stack([pos, vel], axis=1)


def _respond(disc: _Discrete, powers: np.ndarray, s0: np.ndarray, drive: np.ndarray) -> np.ndarray:
    """States s_k of s_{k+1} = Φ s_k + Γa a_k + Γb a_{k+1} from s_0: (2, D), drive a (n + 1, D),
    powers Φ^k (n + 1, 2, 2) (:func:`_powers`) → (n + 1, 2, D); :func:`_propagate` of those
    inputs, in two filter passes over the drive.

    The first-order hold is a 2-tap FIR on the drive, merged into each output's numerator; the
    start enters as Φ^k (s_0 − Γb a_0), which removes the hold's term at k = 0.
    """
    lf, den = scipy.signal.lfilter, disc.denominator
    states = np.stack([lf(disc.hold_pos, den, drive, axis=0), lf(disc.hold_vel, den, drive, axis=0)], axis=1)
    states += (powers.reshape(-1, 2) @ (s0 - np.outer(disc.gamma_b, drive[0]))).reshape(states.shape)
    return states


@functools.lru_cache(maxsize=32)
def _powers(stiffness: float, damping: float, tau_s: float, dt_s: float, count: int) -> np.ndarray:
    """Φ^k for k < count of :func:`_discretise`'s system: (count, 2, 2), by the filters of
    :func:`_propagate`; cached, so read-only."""
    out = _propagate(_discretise(stiffness, damping, tau_s, dt_s), np.eye(2), np.zeros((count - 1, 2, 2)))
    out.setflags(write=False)
    return out


# ---------------------------------------------------------------------------------------------
# The linear DMP (positions, joints, orientation rotation vectors)


@dataclass(frozen=True)
class DMP:
    """A DMP of D coordinates learned from one demonstration.

    Attributes
    ----------
    weights : (n_basis, D) forcing-term weights.
    demo_start, demo_goal : (D,) first and last demo sample.
    demo_tau_s : demo duration (s).
    params : DMPParams used to learn it.
    """

    weights: np.ndarray
    demo_start: np.ndarray
    demo_goal: np.ndarray
    demo_tau_s: float
    params: DMPParams

    @classmethod
    def learn(cls, times_s: np.ndarray, positions: np.ndarray, params: DMPParams = DMPParams()) -> DMP:
        """Fit a DMP to a demonstration.

        Parameters
        ----------
        times_s : (N,) increasing sample times, N ≥ 3.
        positions : (N, D) samples.
        """
        t = np.asarray(times_s, dtype=float)
        y = np.asarray(positions, dtype=float)
        _check_demo(t, y)
        t, y, yd, ydd = _resample(t, y, params)
        tau = float(t[-1])
        x = phase(t, tau, params)
        k, d = params.stiffness, params.damping_value
        g, y0 = y[-1], y[0]
        # The residual of the spring-damper alone; the −K(g − y₀)x term of the model is added at
        # rollout as the change of (g − y₀) from the demo, so f ≈ 0 wherever the demo rests and
        # the last basis (half outside the demo) extrapolates to zero past τ instead of to noise.
        target = (tau**2 * ydd + d * tau * yd) / k - (g - y)
        weights = _fit(x, target, basis_count(tau, params), params)
        return cls(weights=weights, demo_start=y0.copy(), demo_goal=g.copy(), demo_tau_s=tau,
                   params=params)

    def rollout(
        self,
        start: np.ndarray,
        goal: np.ndarray,
        tau_s: float,
        dt_s: float,
        coupling: Coupling | None = None,
        start_velocity: np.ndarray | None = None,
        goal_tolerance: float = 5e-4,
        settle_fraction: float = 0.5,
    ) -> Rollout:
        """Integrate from ``start`` to ``goal`` over ``tau_s`` on a grid of step ``dt_s``.

        The output runs past ``tau_s`` until every coordinate stays within ``goal_tolerance``
        (Euclidean) of the goal (and stops there), for at most ``settle_fraction · tau_s`` more.

        Parameters
        ----------
        start, goal : (D,).
        tau_s, dt_s : duration and step (s), both > 0.
        coupling : optional, for D = 3 only.
        start_velocity : (D,) per second; default zero (the robot is at rest).
        goal_tolerance : in the coordinates' unit.
        settle_fraction : longest settling tail as a fraction of tau_s.
        """
        start, goal, start_velocity = self._check_rollout(start, goal, tau_s, dt_s, coupling,
                                                          start_velocity, goal_tolerance,
                                                          settle_fraction)
        free = self._free(start, goal, start_velocity, tau_s, dt_s, settle_fraction)
        states = free.states
        if coupling is not None:
            states = _couple(free.disc, states, goal, coupling, max(1, int(getattr(coupling, "hold_steps", 1))))
        end = _settled_index(np.linalg.norm(states[:, 0], axis=1) / goal_tolerance, free.n_main)
        converged = end is not None
        end = len(states) - 1 if end is None else end
        return Rollout(times_s=free.times_s[: end + 1], positions=states[: end + 1, 0] + goal,
                       velocities=states[: end + 1, 1].copy(), converged=converged)

    def _free(self, start: np.ndarray, goal: np.ndarray, start_velocity: np.ndarray, tau_s: float,
              dt_s: float, settle_fraction: float) -> _FreeRollout:
        """The uncoupled states on the whole grid (τ plus the longest settling)."""
        n_main = max(1, int(round(tau_s / dt_s)))
        n = n_main + int(math.ceil(settle_fraction * tau_s / dt_s))
        times = np.arange(n + 1) * dt_s
        p = self.params
        system = (p.stiffness, p.damping_value, float(tau_s), float(dt_s))
        disc = _discretise(*system)
        x = phase(times, tau_s, p)
        shift = (goal - start) - (self.demo_goal - self.demo_start)
        drive = p.stiffness * (forcing(x, self.weights, p) - np.outer(x * gate(x, p), shift)) / tau_s**2
        states = _respond(disc, _powers(*system, n + 1), np.stack([start - goal, start_velocity]), drive)
        return _FreeRollout(times, states, n_main, disc)

    def _check_rollout(self, start, goal, tau_s, dt_s, coupling, start_velocity, goal_tolerance,
                       settle_fraction):
        dims = self.weights.shape[1]
        start = _vector("start", start, dims)
        goal = _vector("goal", goal, dims)
        start_velocity = np.zeros(dims) if start_velocity is None else _vector("start_velocity", start_velocity, dims)
        _check_positive(goal_tolerance=goal_tolerance)
        _check_grid(tau_s, dt_s, settle_fraction)
        if coupling is not None and dims != 3:
            raise ValueError(f"a coupling term needs a 3-D DMP, this one has {dims} coordinates")
        return start, goal, start_velocity


def _check_positive(**values: float) -> None:
    for name, value in values.items():
        if not (math.isfinite(value) and value > 0.0):
            raise ValueError(f"{name} must be finite and > 0, got {value}")


def _check_grid(tau_s: float, dt_s: float, settle_fraction: float) -> None:
    _check_positive(tau_s=tau_s, dt_s=dt_s)
    if dt_s > tau_s:
        raise ValueError(f"dt_s ({dt_s}) must not exceed tau_s ({tau_s})")
    if not (math.isfinite(settle_fraction) and settle_fraction >= 0.0):
        raise ValueError(f"settle_fraction must be finite and >= 0, got {settle_fraction}")


def _settled_index(error: np.ndarray, n_main: int) -> int | None:
    """First index ≥ n_main from which error (in units of its tolerance) stays below 1, or None."""
    outside = np.flatnonzero(error >= 1.0)
    last_outside = outside[-1] if len(outside) else -1
    if last_outside == len(error) - 1:
        return None
    return max(n_main, last_outside + 1)


@dataclass(frozen=True)
class _FreeRollout:
    """Uncoupled states s = (y − g, ẏ) of a rollout on its whole grid."""

    times_s: np.ndarray   # (n + 1,)
    states: np.ndarray    # (n + 1, 2, D)
    n_main: int           # index of t = τ
    disc: _Discrete


def _block(disc: _Discrete, m: int) -> tuple[list, list]:
    """Φ^m and Σᵢ Φ^i Γc (i < m): m steps with one coupling value held, as nested lists."""
    phi_m = np.linalg.matrix_power(disc.phi, m)
    acc = np.zeros(2)
    power = np.eye(2)
    for _ in range(m):
        acc += power @ disc.gamma_c
        power = power @ disc.phi
    return phi_m.tolist(), acc.tolist()


def _couple(disc: _Discrete, free: np.ndarray, goal: np.ndarray, coupling: Coupling,
            hold_steps: int) -> np.ndarray:
    """States (n+1, 2, 3) of the rollout with the coupling added to the uncoupled ``free`` ones.

    By linearity the coupled state is ``free + δ`` with δ_{k+1} = Φ δ_k + Γc c_k. The coupling is
    evaluated every ``hold_steps`` grid steps and held in between, so the scalar loop jumps a
    whole block at a time with the exact block transition; it runs only while the coupling is
    active, and elsewhere δ decays freely and is evaluated in bulk. The returned states are
    the exact response at every grid step to the held coupling.
    """
    n1 = len(free)
    steps = np.arange(n1)
    held_at = []   # (first step, steps held, acceleration) of every coupling evaluation
    delta = np.zeros((n1, 2, 3))
    pos_free = free[:, 0] + goal
    vfree = free[:, 1].tolist()
    pfree = pos_free.tolist()
    blocks = {}
    k = 0
    while k < n1 - 1:
        # Next step where the coupling may act, given the freely decaying deviation.
        candidates = np.flatnonzero(coupling.active(steps[k:-1], pos_free[k:-1] + delta[k:-1, 0],
                                                    free[k:-1, 1] + delta[k:-1, 1]))
        if not len(candidates):
            break
        k += int(candidates[0])
        dx, dy, dz = delta[k, 0].tolist()
        ex, ey, ez = delta[k, 1].tolist()
        while k < n1 - 1:
            fx, fy, fz = pfree[k]
            vx, vy, vz = vfree[k]
            acc = coupling.acceleration([fx + dx, fy + dy, fz + dz], [vx + ex, vy + ey, vz + ez], k)
            if acc is None:
                break
            m = min(hold_steps, n1 - 1 - k)
            if m not in blocks:
                blocks[m] = _block(disc, m)
            ((p11, p12), (p21, p22)), (g1, g2) = blocks[m]
            ax, ay, az = acc
            held_at.append((k, m, acc))
            dx, ex = p11 * dx + p12 * ex + g1 * ax, p21 * dx + p22 * ex + g2 * ax
            dy, ey = p11 * dy + p12 * ey + g1 * ay, p21 * dy + p22 * ey + g2 * ay
            dz, ez = p11 * dz + p12 * ez + g1 * az, p21 * dz + p22 * ez + g2 * az
            k += m
        # Free decay of the deviation from step k on, for the search of the next active step.
        delta[k:] = _propagate(disc, np.array([[dx, dy, dz], [ex, ey, ez]]), np.zeros((n1 - 1 - k, 2, 3)))
        k += 1
    held = np.zeros((n1 - 1, 3))
    if held_at:
        starts, lengths, values = zip(*held_at)
        rows = np.repeat(np.asarray(starts), lengths) + (np.arange(sum(lengths)) - np.repeat(
            np.cumsum(lengths) - np.asarray(lengths), lengths))
        held[rows] = np.repeat(np.asarray(values), lengths, axis=0)
    kicks = disc.gamma_c[None, :, None] * held[:, None, :]
    return free + _propagate(disc, np.zeros((2, 3)), kicks)


# ---------------------------------------------------------------------------------------------
# Cartesian DMP: position + unit-quaternion orientation


def quat_log_continuous(quaternions: np.ndarray, reference: np.ndarray | None = None) -> np.ndarray:
    """Rotation vectors of a quaternion sequence without the jump at π: (N, 4) → (N, 3).

    Signs are made continuous along the sequence first, then angles run over [0, 2π) so the
    vectors are continuous (a tool turning more than half a turn about its axis). ``reference``
    (3,) picks, for the first sample, the representation nearest to it.
    """
    # Normalised (the first with w ≥ 0, as quat_normalize) and sign-continuous, in one copy:
    # the signs of the neighbours' dot products do not depend on the norms.
    q = np.array(quaternions, dtype=float)
    norm = np.sqrt(np.einsum("ni,ni->n", q, q))
    if np.any(norm < 1e-12):
        raise ValueError("quaternion of zero norm")
    signs = np.empty(len(q))
    signs[0] = -1.0 if q[0, 3] < 0.0 else 1.0
    np.sign(np.einsum("ni,ni->n", q[1:], q[:-1]) + 1e-300, out=signs[1:])
    q /= norm[:, None]
    q *= np.cumprod(signs)[:, None]
    if reference is not None:
        r = quat_exp(reference)
        if float(np.dot(q[0], r)) < 0.0:
            q = -q
    # 2 atan2(|v|, w) runs over [0, 2π) as w changes sign along the sequence, where quat_log
    # would fold the angle back below π; e → 2 v as |v| → 0.
    v = q[:, :3]
    s = np.sqrt(np.einsum("ni,ni->n", v, v))
    angle = 2.0 * np.arctan2(s, q[:, 3])
    return v * np.where(s > 1e-12, angle / np.maximum(s, 1e-12), 2.0)[:, None]


def _times_quat(q: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Hamilton products q ⊗ c of quaternions q (N, 4) with one quaternion c (4,), scalar-last:
    one product with the 4×4 matrix of right multiplication by c (N, 4)."""
    x, y, z, w = (float(v) for v in c)
    right = np.array([[w, -z, y, -x],
                      [z, w, -x, -y],
                      [-y, x, w, -z],
                      [x, y, z, w]])
    return q @ right


@dataclass(frozen=True)
class CartesianDMP:
    """Position DMP plus orientation DMP of a TCP path, integrated as one 6-D linear system.

    Attributes
    ----------
    dmp : DMP over (x, y, z) in m and e = log(q ⊗ ḡ_demo) in rad.
    demo_goal_quat : (4,) last demo orientation.
    demo_start_rotvec : (3,) e at the demo start (picks the branch of a new start).
    """

    dmp: DMP
    demo_goal_quat: np.ndarray
    demo_start_rotvec: np.ndarray

    @classmethod
    def learn(cls, times_s: np.ndarray, poses: np.ndarray, params: DMPParams = DMPParams()) -> CartesianDMP:
        """Fit to a TCP path: times (N,), poses (N, 7) ``[x, y, z, qx, qy, qz, qw]``."""
        poses = np.asarray(poses, dtype=float)
        if poses.ndim != 2 or poses.shape[1] != 7:
            raise ValueError(f"poses must have shape (N, 7), got {list(poses.shape)}")
        _check_demo(np.asarray(times_s, dtype=float), poses)
        goal = quat_normalize(poses[-1, 3:])
        # Unwrapped from the goal backwards, so that e is exactly 0 at the goal however far the
        # tool turned before it (quat_log_continuous normalises).
        e = quat_log_continuous(_times_quat(poses[:, 3:], quat_conjugate(goal))[::-1])[::-1]
        return cls(dmp=DMP.learn(times_s, np.concatenate([poses[:, :3], e], axis=1), params),
                   demo_goal_quat=goal, demo_start_rotvec=e[0])

    def rollout(
        self,
        start_pose: np.ndarray,
        goal_pose: np.ndarray,
        tau_s: float,
        dt_s: float,
        field: CouplingField | None = None,
        start_velocity_m_s: np.ndarray | None = None,
        goal_tolerance_m: float = 5e-4,
        goal_tolerance_rad: float = 1e-3,
        settle_fraction: float = 0.5,
        start_angular_velocity_rad_s: np.ndarray | None = None,
    ) -> CartesianRollout:
        """TCP poses from ``start_pose`` to ``goal_pose`` (7,) over ``tau_s``, step ``dt_s``.

        ``field`` couples into the position only (the orientation follows the demo), stepped
        with the rollout; ``start_velocity_m_s`` (3,) and ``start_angular_velocity_rad_s`` (3,,
        base frame) give the TCP's twist at the start, default rest (a rollout continuing a
        moving arm). The output ends once both position and orientation have settled at the
        goal (for at most ``settle_fraction · tau_s`` after τ).
        """
        free = self._free(start_pose, goal_pose, tau_s, dt_s, start_velocity_m_s, settle_fraction,
                          start_angular_velocity_rad_s)
        states = free.states[:, :, :3]
        if field is not None:
            coupling = field.bind(free.times_s, free.quaternions)
            states = _couple(free.disc, np.ascontiguousarray(states), free.goal[:3], coupling,
                             max(1, int(getattr(coupling, "hold_steps", 1))))
        return free.finish((states[:, 0] + free.goal[:3])[None], states[None, :, 1], goal_tolerance_m,
                           goal_tolerance_rad)[0]

    def rollouts(
        self,
        start_pose: np.ndarray,
        goal_pose: np.ndarray,
        tau_s: float,
        dt_s: float,
        field: DetourField,
        start_velocity_m_s: np.ndarray | None = None,
        goal_tolerance_m: float = 5e-4,
        goal_tolerance_rad: float = 1e-3,
        settle_fraction: float = 0.5,
        start_angular_velocity_rad_s: np.ndarray | None = None,
    ) -> tuple[CandidateRollouts, object]:
        """Like :meth:`rollout`, once per detour ``field`` plans for the free path, in its order
        (best first; empty when it plans none), and the field's detours themselves."""
        _check_positive(goal_tolerance_m=goal_tolerance_m, goal_tolerance_rad=goal_tolerance_rad)
        free = self._free(start_pose, goal_pose, tau_s, dt_s, start_velocity_m_s, settle_fraction,
                          start_angular_velocity_rad_s)
        positions = free.states[:, 0, :3] + free.goal[:3]
        velocities = free.states[:, 1, :3]
        detours = field.detours(free.times_s, positions, free.quaternions)
        return CandidateRollouts(free, positions, velocities, detours, goal_tolerance_m, goal_tolerance_rad), detours

    def _free(self, start_pose, goal_pose, tau_s, dt_s, start_velocity_m_s, settle_fraction,
              start_angular_velocity_rad_s=None) -> _FreeCartesian:
        start_pose = _vector("start_pose", start_pose, 7)
        goal_pose = _vector("goal_pose", goal_pose, 7)
        goal_q = quat_normalize(goal_pose[3:])
        e0 = quat_log_continuous(_times_quat(start_pose[None, 3:], quat_conjugate(goal_q)),
                                 reference=self.demo_start_rotvec)[0]
        start = np.concatenate([start_pose[:3], e0])
        goal = np.concatenate([goal_pose[:3], np.zeros(3)])
        velocity = np.zeros(6)
        if start_velocity_m_s is not None:
            velocity[:3] = _vector("start_velocity_m_s", start_velocity_m_s, 3)
        if start_angular_velocity_rad_s is not None:
            velocity[3:] = self._rotvec_rate(start_pose[3:], goal_q, e0,
                                             _vector("start_angular_velocity_rad_s", start_angular_velocity_rad_s, 3))
        _check_grid(tau_s, dt_s, settle_fraction)
        free = self.dmp._free(start, goal, velocity, tau_s, dt_s, settle_fraction)
        e = free.states[:, 0, 3:]
        quats = _times_quat(quat_exp(e), goal_q)            # unit: a product of unit quaternions
        quats *= np.where(quats[:, 3:] < 0.0, -1.0, 1.0)     # scalar part ≥ 0, as quat_normalize
        return _FreeCartesian(free.times_s, free.states, free.n_main, free.disc, goal, quats,
                              np.sqrt(np.einsum("ni,ni->n", e, e)))


    def _rotvec_rate(self, start_quat: np.ndarray, goal_quat: np.ndarray, e0: np.ndarray,
                     angular_velocity_rad_s: np.ndarray) -> np.ndarray:
        """d/dt of the orientation state e = log(q ⊗ ḡ) for q turning at ω (base frame):
        (3,) rad/s, by a central difference of q(±h) = exp(±ω h) ⊗ q0 (h = 1 ms: O(h²) off)."""
        h_s = 1e-3
        turned = quat_multiply(quat_exp(np.outer([h_s, -h_s], angular_velocity_rad_s)), quat_normalize(start_quat)[None])
        e = quat_log_continuous(quat_multiply(turned, quat_conjugate(goal_quat)[None]), reference=e0)
        return (e[0] - e[1]) / (2.0 * h_s)


@dataclass(frozen=True)
class _FreeCartesian(_FreeRollout):
    """The uncoupled Cartesian states and the orientation they give, on the whole grid."""

    goal: np.ndarray              # (6,) position and rotation vector (0) of the goal
    quaternions: np.ndarray       # (n + 1, 4)
    rotation_error_rad: np.ndarray  # (n + 1,) angle from the goal orientation

    def finish(self, positions: np.ndarray, velocities: np.ndarray, tolerance_m: float,
               tolerance_rad: float) -> list[CartesianRollout]:
        """The rollouts of K candidate positions (K, n + 1, 3) and velocities, each cut where both
        its position and the orientation have settled."""
        _check_positive(goal_tolerance_m=tolerance_m, goal_tolerance_rad=tolerance_rad)
        offset = positions - self.goal[:3]
        error = np.maximum(np.sqrt(np.einsum("knd,knd->kn", offset, offset)) / tolerance_m,
                           self.rotation_error_rad / tolerance_rad)
        out = []
        for candidate_error, candidate_positions, candidate_velocities in zip(error, positions, velocities):
            end = _settled_index(candidate_error, self.n_main)
            converged = end is not None
            cut = slice(0, (len(candidate_error) - 1 if end is None else end) + 1)
            out.append(CartesianRollout(
                times_s=self.times_s[cut],
                poses=np.concatenate([candidate_positions[cut], self.quaternions[cut]], axis=1),
                linear_velocities_m_s=candidate_velocities[cut].copy(), converged=converged))
        return out


class CandidateRollouts(Sequence):
    """The rollouts of a free path's detours (:meth:`CartesianDMP.rollouts`), best first, each
    built when first asked for: a plan usually converts only the first."""

    def __init__(self, free: _FreeCartesian, positions: np.ndarray, velocities: np.ndarray, detours,
                 tolerance_m: float, tolerance_rad: float) -> None:
        self._free, self._positions, self._velocities = free, positions, velocities
        self._detours, self._tolerances = detours, (tolerance_m, tolerance_rad)
        self._built: dict[int, CartesianRollout] = {}

    def __len__(self) -> int:
        return len(self._detours)

    def __getitem__(self, k):
        if isinstance(k, slice):
            return [self[i] for i in range(*k.indices(len(self)))]
        k = range(len(self))[k]            # IndexError out of range; negative from the end
        if k not in self._built:
            displacement, velocity = self._detours.candidate(k)
            self._built[k] = self._free.finish((self._positions + displacement)[None],
                                               (self._velocities + velocity)[None], *self._tolerances)[0]
        return self._built[k]


def _vector(name: str, value, size: int) -> np.ndarray:
    v = np.asarray(value, dtype=float)
    if v.shape != (size,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be {size} finite numbers, got {np.asarray(value).tolist()!r}")
    return v


def _check_demo(t: np.ndarray, y: np.ndarray) -> None:
    if t.ndim != 1 or len(t) < 3:
        raise ValueError(f"a demo needs at least 3 samples, got times of shape {list(t.shape)}")
    if y.ndim != 2 or len(y) != len(t):
        raise ValueError(f"demo positions must have shape ({len(t)}, D), got {list(y.shape)}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y))):
        raise ValueError("demo times and positions must be finite")
    if np.any(np.diff(t) <= 0.0):
        i = int(np.argmax(np.diff(t) <= 0.0)) + 1
        raise ValueError(f"demo times must increase, got {t[i]} after {t[i - 1]} at index {i}")
