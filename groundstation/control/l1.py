"""L1 adaptive module of the paper (eqs. 6–9, 13): state predictor, adaptation law, filter.

Two forms share the same verbs (``uninitialized_state``, ``initial_state``, ``step``,
``d_hat``, ``d_hat_filtered``, ``mpc_d_hat``):

* :class:`L1Adaptive`, the full-state form of the simulation study. Partial state
  ``z = [v (world ENU, m/s), ω (body FLU, rad/s)]``, input ``ū = [η N, τ N·m]``, uncertainty
  ``σ̂ = [σ_m (thrust N, τx, τy, τz N·m), σ_um (body-x, body-y force N)]`` entering through
  ``G = [G1 G2]`` (eq. 6 and the definition of G1, G2 below it).
* :class:`L1Translational`, the form of the physical experiments run on the ground station
  (Sec. IV-B): ``z = v`` (world), input the kinematic world acceleration setpoint ``a``
  (gravity excluded, as sent over MAVLink), nominal model ``v̇ = a``, ``G = I`` so σ̂ is a
  world acceleration in m/s².

One control step ``k`` (Algorithms 1–2, lines 4–6):

1. Propagate the predictor (eq. 6) from ``k−1`` to ``k`` with one fixed step of the 5th-order
   Dormand–Prince method (the paper's "fifth-order RK", Sec. III-C), using the input ``ū``
   actually applied over ``[k−1, k]`` and ``σ̂(k−1)``.
2. Adaptation law (eq. 9): ``σ̂(k) = G⁻¹(x_k) (e^{AT} − I)⁻¹ A e^{AT} (z_k − ẑ_k)``, then the
   projection ``|σ̂_i| ≤ bound_i`` (a box, so projection is a per-channel clip).
3. Filter (eq. 13): ``u_L1(k) = (u_L1(k−1) + σ̂_m(k)) e^{−γT} − σ̂_m(k)``; without a filter
   ``u_L1 = −σ̂_m``.

Which measurement the predictor uses over a step (``L1Config.predictor_inputs``)
    Eq. (6) is continuous; its measured terms, namely ``R`` (in ``G1 ū`` and ``G σ̂``),
    ``ω×Jω``, the residual ``d_θ,z(x, ū)`` and the ``z`` in ``A(ẑ − z)``, must be given
    values between the samples ``x_{k−1}`` and ``x_k``. ``ū`` and ``σ̂(k−1)`` are piecewise
    constant by construction (zero-order hold, eq. 9).

    * ``"interpolate"`` (default): along the straight line from ``x_{k−1}`` to ``x_k``
      (quaternion renormalised), both known when step k runs. This is the closer
      discretisation of eq. (6), the one in which the paper's RK5 does real work, and it keeps
      the law's closed form below during accelerated flight. In the manoeuvring scenario of
      tests/test_l1.py run at T = 0.02 s, its worst channel was 2.2 % off against 6.5 % for
      "hold" (the closed form alone accounts for 2.0 %).
    * ``"hold"``: the terms of ``x_{k−1}``, held over the step, as L1Quad does (its predictor
      uses the previous step's R, inputs, σ̂ and prediction error). The predictor is then
      linear with constant forcing and RK5 just reproduces ``e^{AT}`` to ``O((aT)^6)``. It
      costs one nominal-model evaluation instead of one batched evaluation of six stages.

What a constant σ converges to (a property of eq. 9, not of this code)
    For a constant uncertainty and a vehicle in equilibrium, the law converges to
    ``σ̂ = G⁻¹ e^{AT} G σ``, i.e. ``e^{a_i T} σ`` channel-wise while the attitude is constant:
    eq. (9) chooses σ̂(k) to cancel the prediction error ``e^{AT} z̃`` over the *next* period,
    which makes it a dead-beat error controller whose estimate lags the true σ by the factor
    ``e^{AT}``. With A = −I and T = 0.02 s that is 0.980 (2 % low); it is under 1 % only for
    ``|a| T ≲ 0.01``. Off equilibrium, with a constant ``ż`` and attitude, "interpolate" keeps
    ``G σ̂ = e^{AT} G σ`` while "hold" gives ``G σ̂ = e^{AT} (G σ + (T Φ⁻¹ − I) ż)`` with
    ``Φ = A⁻¹ (e^{AT} − I)`` and ``T Φ⁻¹ − I ≈ |A| T / 2``. All tend to ``σ`` as T → 0. A
    rotating vehicle adds errors of order ``|ω| T`` in both, as G changes over the step.

Pure: the classes keep only configuration and constants; all evolving quantities live in the
frozen state dataclasses, whose arrays are read-only.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass as plain_dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import Field, model_validator
from pydantic.dataclasses import dataclass

from groundstation.models.nominal import NUMPY, NominalParams, quadrotor_xdot
from quadcommon.config import STRICT, find_config, load_toml
from quadcommon.integrators import DP5_NODES, Derivative, LinearDopri5, dopri5_step
from quadcommon.rotation import quat_to_rotmat
from quadcommon.state import INPUT_DIM, OMEGA, QUAT, STATE_DIM, VEL

__all__ = [
    "FULL_DIM",
    "MATCHED_DIM",
    "TRANSLATIONAL_DIM",
    "Z_ROWS",
    "L1Adaptive",
    "L1Config",
    "L1InputError",
    "L1State",
    "L1Translational",
    "L1TranslationalState",
    "adaptation_gain",
    "load_l1_config",
    "lowpass_step",
    "project_box",
]

Array = NDArray[np.float64]
ResidualZ = Callable[[np.ndarray, np.ndarray], np.ndarray]

FULL_DIM = 6
"""Size of z = [v, ω] and of σ̂ = [σ_m, σ_um] in the full-state form."""
MATCHED_DIM = 4
"""Matched channels σ_m = [thrust, τx, τy, τz], the ones the input can cancel."""
TRANSLATIONAL_DIM = 3
"""Size of z = v and of σ̂ (world acceleration) in the translational form."""
Z_ROWS = np.r_[VEL, OMEGA]
"""Rows of the 13-state x that form z = [v, ω]."""

_QUAT_NORM_TOL = 1e-2  # a measured quaternion further than this from unit norm is rejected


class L1InputError(ValueError):
    """A measurement or input given to the L1 module is malformed (shape, NaN/inf)."""


# --------------------------------------------------------------------------- configuration

NegativeRate = Annotated[float, Field(lt=0)]
PositiveFloat = Annotated[float, Field(gt=0)]


@dataclass(config=STRICT)
class L1Config:
    """Settings of the L1 module (``configs/l1/*.toml``); the sample time T comes from the loop.

    The form follows from ``len(a_diag)``: 6 is the full-state form (z = [v, ω]), 3 the
    translational form (z = v).
    """

    a_diag: tuple[NegativeRate, ...]
    """Diagonal of the Hurwitz matrix A of eq. (6), 1/s, each < 0; order of z."""
    cutoff_radps: tuple[PositiveFloat, ...] | None = None
    """Cut-off γ of the first-order low-pass filter of eq. (13), rad/s, one per matched
    channel (4 in the full form: thrust, τx, τy, τz; 3 in the translational form: x, y, z).
    Absent (None): identity filter, ``u_L1 = −σ̂_m`` (the paper's simulation study)."""
    sigma_bound: tuple[PositiveFloat, ...] | None = None
    """Projection bound: ``|σ̂_i| ≤ sigma_bound[i]``, in σ̂'s units (full form: N, N·m ×3, N,
    N; translational form: m/s² world). Absent (None): no projection."""
    predictor_inputs: Literal["interpolate", "hold"] = "interpolate"
    """How eq. (6)'s measured terms (R, ω, z, the residual) vary over ``[k−1, k]``:
    "interpolate" follows the straight line from ``x_{k−1}`` to ``x_k`` (both are known at
    step k); "hold" keeps those of ``x_{k−1}`` (L1Quad), which biases σ̂ by about
    ``(|a| T / 2) ż`` in accelerated flight. See the module docstring."""
    int_estimate: Literal["raw", "filtered"] = "raw"
    """Which estimate the Int variant puts into the MPC's model (eqs. 10-11): "raw" is
    ``d̂ = G σ̂`` (:meth:`L1Adaptive.d_hat`), as in the paper's simulation study; "filtered"
    passes the matched channels through the low-pass filter first, ``G [F σ̂_m; σ̂_um]``
    (:meth:`L1Adaptive.d_hat_filtered`; in the translational form ``F σ̂ = −u_L1``), as the
    paper's physical experiments filter σ̂ "for both proposed schemes" (Sec. IV-B)."""
    residual_input: Literal["baseline", "applied"] = "baseline"
    """The input at which the predictor evaluates the learned residual ``d_θ,z`` of eq. (6):
    "baseline" is ``u_b = ū − u_L1``, the MPC's part of the applied command, at which the MPC's
    own model (eqs. 4-5) evaluates it, so the two agree and σ̂ is what the MPC's model lacks;
    "applied" is ``ū = u_b + u_L1``, eq. (6) read literally, which leaves the change
    ``d_θ(ū) − d_θ(u_b)`` unseen by both (a steady bias in Direct). The same in Int, where
    ``ū = u*_0``. The nominal part and ``G1 ū`` always take the applied ū. See
    docs/controllers.md."""

    @model_validator(mode="after")
    def _sizes(self) -> L1Config:
        n = len(self.a_diag)
        if n not in (FULL_DIM, TRANSLATIONAL_DIM):
            raise ValueError(
                f"a_diag must have {FULL_DIM} entries (z = [v, ω]) or {TRANSLATIONAL_DIM} "
                f"(z = v), got {n}"
            )
        n_matched = MATCHED_DIM if n == FULL_DIM else TRANSLATIONAL_DIM
        if self.cutoff_radps is not None and len(self.cutoff_radps) != n_matched:
            raise ValueError(
                f"cutoff_radps must have {n_matched} entries (one per matched channel) for a "
                f"{n}-entry a_diag, got {len(self.cutoff_radps)}"
            )
        if self.sigma_bound is not None and len(self.sigma_bound) != n:
            raise ValueError(
                f"sigma_bound must have {n} entries (one per σ̂ channel), "
                f"got {len(self.sigma_bound)}"
            )
        return self

    @property
    def dim(self) -> int:
        """Size of z and σ̂: 6 (full form) or 3 (translational form)."""
        return len(self.a_diag)


def load_l1_config(name_or_path: str | Path) -> L1Config:
    """Load ``configs/l1/<name>.toml`` or a TOML file at a path."""
    return load_toml(find_config(name_or_path, "l1"), L1Config)


# --------------------------------------------------------------------------- the three parts


def adaptation_gain(a_diag: ArrayLike, sample_time_s: float) -> Array:
    """Diagonal of ``(e^{AT} − I)⁻¹ A e^{AT}`` for diagonal A (eq. 9), 1/s.

    Per channel ``a e^{aT} / (e^{aT} − 1) = a / (1 − e^{−aT})``; positive for ``a < 0``.
    """
    a = np.asarray(a_diag, dtype=float)
    return a / -np.expm1(-a * sample_time_s)


def lowpass_step(u_prev: Array, sigma_m: Array, decay: Array | None) -> Array:
    """Eq. (13): ``u_L1(k) = (u_L1(k−1) + σ̂_m(k)) e^{−γT} − σ̂_m(k)``; ``decay = e^{−γT}``.

    This is the exact zero-order-hold discretisation of ``−F(s) σ̂_m`` with
    ``F(s) = γ / (s + γ)`` (eq. 8). ``decay=None`` is the identity filter: ``u_L1 = −σ̂_m``.
    """
    if decay is None:
        return -sigma_m
    return (u_prev + sigma_m) * decay - sigma_m


def project_box(sigma: Array, bound: Array | None) -> Array:
    """Euclidean projection of σ̂ onto the box ``|σ̂_i| ≤ bound_i`` (a per-channel clip)."""
    if bound is None:
        return sigma
    return np.clip(sigma, -bound, bound)


# Stage times of the Dormand–Prince step, as fractions of the step (quadcommon.integrators).
_DP5_NODES = np.array(DP5_NODES)


def _rotate(q_wxyz: Array, v: Array) -> Array:
    """``R(q_i) v`` for unit quaternions ``q_wxyz`` (n, 4) and one vector ``v`` (3)."""
    w, r = q_wxyz[:, :1], q_wxyz[:, 1:]
    t = 2.0 * _cross(r, v)
    return v + w * t + _cross(r, t)


def _cross(a: Array, b: Array) -> Array:
    """Row-wise ``a × b`` for (n, 3) ``a`` and (3,) or (n, 3) ``b`` (np.cross is slower here)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _residual_rows(fn: ResidualZ, batched: bool, xs: Array, u: Array, out_dim: int) -> Array:
    """``d_θ,z`` at each row of ``xs`` (n, state) for one input ``u``, as (n, out_dim)."""
    if batched:
        d = np.asarray(fn(xs, u), dtype=float)
    else:
        d = np.stack([np.asarray(fn(xi, u), dtype=float) for xi in xs])
    if d.shape != (len(xs), out_dim):
        want = f"({len(xs)}, {out_dim})" if batched else f"({out_dim},)"
        got = d.shape if batched else d.shape[1:]
        raise L1InputError(f"L1: residual_z must return shape {want}, got {got}")
    return d


def _frozen(a: ArrayLike) -> Array:
    out = np.array(a, dtype=float)  # a copy: the state never aliases the caller's arrays
    out.setflags(write=False)
    return out


def _finite_vector(name: str, value: ArrayLike, size: int) -> Array:
    v = np.asarray(value, dtype=float)
    if v.shape != (size,):
        raise L1InputError(f"L1: {name} must have shape ({size},), got {v.shape}")
    if not np.isfinite(v).all():
        raise L1InputError(
            f"L1: {name} has non-finite entries at {np.flatnonzero(~np.isfinite(v))}"
        )
    return v


def _residual_input(
    config: L1Config, u_applied: Array, u_baseline: ArrayLike | None, size: int
) -> Array:
    """The input at which the predictor evaluates the residual (``L1Config.residual_input``)."""
    if u_baseline is None or config.residual_input == "applied":
        return u_applied
    return _finite_vector("u_baseline", u_baseline, size)


def _check_config(config: L1Config, dim: int, form: str) -> None:
    if config.dim != dim:
        raise ValueError(
            f"{form} needs an L1 config with {dim} entries in a_diag, got {config.dim}"
        )


def _check_sample_time(sample_time_s: float) -> float:
    T = float(sample_time_s)
    if not (np.isfinite(T) and T > 0):
        raise ValueError(f"L1 sample time must be a positive number of seconds, got {T}")
    return T


class _IntEstimate:
    """``mpc_d_hat`` of both forms: the estimate the Int variant holds in the MPC's model."""

    config: L1Config

    def mpc_d_hat(self, state, x=None) -> Array:
        """:meth:`d_hat` or :meth:`d_hat_filtered`, as ``config.int_estimate`` says."""
        if self.config.int_estimate == "filtered":
            return self.d_hat_filtered(state, x)
        return self.d_hat(state, x)


# --------------------------------------------------------------------------- full-state form


@plain_dataclass(frozen=True)
class L1State:
    """State of the full-state L1 module after step ``k`` (read-only arrays)."""

    z_hat: Array
    """Predicted ẑ(k) = [v̂ world ENU m/s (3), ω̂ body FLU rad/s (3)]."""
    sigma_hat: Array
    """σ̂(k) after projection: [σ_m: thrust N, τx, τy, τz N·m; σ_um: body-x, body-y force N]."""
    u_l1: Array
    """u_L1(k) = −F σ̂_m (eq. 8/13): [thrust N, τx, τy, τz N·m], to add to the baseline input."""
    initialized: bool
    """False for :meth:`L1State.uninitialized`; the next ``step`` then only sets ẑ ← z."""
    x_prev: Array
    """Measurement x(k) (13), where the predictor's measured terms start on [k, k+1]."""

    @staticmethod
    def uninitialized() -> L1State:
        """A state to start from when no measurement is known yet (Algorithm 1, line 1)."""
        zeros = _frozen(np.zeros(FULL_DIM))
        u0, x0 = _frozen(np.zeros(MATCHED_DIM)), _frozen(np.zeros(STATE_DIM))
        return L1State(zeros, zeros, u0, False, x0)


class L1Adaptive(_IntEstimate):
    """The full-state L1 module, eqs. (6)–(9) and (13), on ``z = [v, ω]``.

    Parameters
    ----------
    config
        A and the filter/projection settings; ``config.dim`` must be 6.
    nominal
        What the controller believes about the vehicle (m, diagonal J, g); the predictor's
        nominal part is ``groundstation.models.nominal.quadrotor_xdot``, rows of v and ω, so
        the L1 predictor, the MPC and the KNODE model share one definition of the dynamics.
    sample_time_s
        T, the period between two calls of :meth:`step` (the controller period), s.
    residual_z
        ``d_θ,z(x, ū) -> (6,)``: the rows ``[v̇ (3), ω̇ (3)]`` of the learned KNODE residual
        only (eq. 6). Do not include ``G σ̂`` (the Int variant's d̂, eq. 11): the predictor adds
        ``G σ̂`` itself, and including it would count the estimate twice. None: no residual.
    residual_batched
        True if ``residual_z`` takes a batch ``x (n, 13)`` with one ``ū (4,)`` and returns
        ``(n, 6)`` (e.g. ``residual_numpy(...)[..., Z_ROWS]``): "interpolate" then evaluates
        the six Dormand–Prince stages in one call instead of six.
    """

    def __init__(
        self,
        config: L1Config,
        nominal: NominalParams,
        sample_time_s: float,
        residual_z: ResidualZ | None = None,
        *,
        residual_batched: bool = False,
    ) -> None:
        _check_config(config, FULL_DIM, "L1Adaptive")
        self.config = config
        self.nominal = nominal
        self.sample_time_s = _check_sample_time(sample_time_s)
        self.residual_z = residual_z
        self.residual_batched = residual_batched
        T = self.sample_time_s
        self._a = np.asarray(config.a_diag, dtype=float)
        self._gain = adaptation_gain(self._a, T)
        self._decay = (
            None if config.cutoff_radps is None else np.exp(-np.asarray(config.cutoff_radps) * T)
        )
        self._bound = None if config.sigma_bound is None else np.asarray(config.sigma_bound)
        self._mass = float(nominal.mass_kg)
        self._inertia = np.asarray(nominal.inertia_diag_kgm2, dtype=float)

    # ----- matrices of eq. (6) and eq. (9)

    @property
    def adaptation_gain(self) -> Array:
        """Diagonal of ``(e^{AT} − I)⁻¹ A e^{AT}`` (eq. 9), 1/s."""
        return self._gain.copy()

    def G(self, x: ArrayLike) -> Array:
        """``G = [G1 G2]`` (6×6) at the attitude of ``x``: columns act on [η, τ, F_bx, F_by].

        ``G1 = [[R e3 / m, 0], [0, J⁻¹]]``, ``G2 = [[R e1 / m, R e2 / m], [0, 0]]``.
        """
        return self._G(self._measurement(x))

    def G_inv(self, x: ArrayLike) -> Array:
        """``G⁻¹`` in closed form: ``σ_[η, F_bx, F_by] = m [e3 e1 e2]ᵀ Rᵀ a_v``, ``σ_τ = J a_ω``."""
        return self._G_inv(self._measurement(x))

    def law_matrix(self, x: ArrayLike) -> Array:
        """``G⁻¹ (e^{AT} − I)⁻¹ A e^{AT}`` (6×6), the map from ``z − ẑ`` to σ̂ (eq. 9)."""
        return self._G_inv(self._measurement(x)) * self._gain[None, :]

    def _G(self, x: Array) -> Array:
        R = quat_to_rotmat(x[QUAT])
        G = np.zeros((FULL_DIM, FULL_DIM))
        G[0:3, 0] = R[:, 2] / self._mass
        G[3:6, 1:4] = np.diag(1.0 / self._inertia)
        G[0:3, 4] = R[:, 0] / self._mass
        G[0:3, 5] = R[:, 1] / self._mass
        return G

    def _G_inv(self, x: Array) -> Array:
        R = quat_to_rotmat(x[QUAT])
        Gi = np.zeros((FULL_DIM, FULL_DIM))
        Gi[0, 0:3] = self._mass * R[:, 2]
        Gi[1:4, 3:6] = np.diag(self._inertia)
        Gi[4, 0:3] = self._mass * R[:, 0]
        Gi[5, 0:3] = self._mass * R[:, 1]
        return Gi

    def z_dynamics(self, x: ArrayLike, u_bar: ArrayLike) -> Array:
        """``[−g e3; −J⁻¹(ω×Jω)] + G1 ū + d_θ,z(x, ū)``: the σ̂-free, error-free part of eq. (6)."""
        x = self._measurement(x)
        u = _finite_vector("u_bar", u_bar, INPUT_DIM)
        return self._z_dynamics(x, u)

    def _z_dynamics(self, x: Array, u: Array, u_res: Array | None = None) -> Array:
        """Nominal rows at the applied ``u``, the residual at ``u_res`` (default ``u``)."""
        f = quadrotor_xdot(x, u, self.nominal, NUMPY)[Z_ROWS]
        if self.residual_z is not None:
            f = f + self._residual(x, u if u_res is None else u_res)
        return f

    def _residual(self, x: Array, u: Array) -> Array:
        return _residual_rows(self.residual_z, self.residual_batched, x[None, :], u, FULL_DIM)[0]

    # ----- the verbs

    def initial_state(self, x: ArrayLike) -> L1State:
        """Algorithms 1–2, line 1: ``ẑ ← z``, ``σ̂ ← 0``, ``u_L1 ← 0``."""
        x = self._measurement(x)
        return L1State(
            z_hat=_frozen(x[Z_ROWS]),
            sigma_hat=_frozen(np.zeros(FULL_DIM)),
            u_l1=_frozen(np.zeros(MATCHED_DIM)),
            initialized=True,
            x_prev=_frozen(x),
        )

    def step(
        self,
        state: L1State,
        x: ArrayLike,
        u_bar: ArrayLike,
        *,
        u_baseline: ArrayLike | None = None,
    ) -> L1State:
        """One control step: predictor ``k−1 → k`` (eq. 6, RK5), σ̂(k) (eq. 9), u_L1(k) (eq. 13).

        ``x`` is the measurement at step k (13); ``u_bar`` the input actually applied over
        ``[k−1, k]``, i.e. ``u_b + u_L1`` in the Direct variant, ``u*_0`` in the Int variant;
        ``u_baseline`` its baseline part ``u_b`` (default ``u_bar``), where the residual is
        evaluated if ``config.residual_input`` is "baseline". An uninitialized ``state`` is
        initialised from ``x`` instead. Raises :class:`L1InputError` on a malformed or
        non-finite ``x`` / ``u_bar``.
        """
        x = self._measurement(x)
        u = _finite_vector("u_bar", u_bar, INPUT_DIM)
        u_res = _residual_input(self.config, u, u_baseline, INPUT_DIM)
        if not state.initialized:
            return self.initial_state(x)
        rhs = _FULL_PREDICTORS[self.config.predictor_inputs](self, state, x, u, u_res)
        z_hat = dopri5_step(rhs, 0.0, np.asarray(state.z_hat), self.sample_time_s)
        if not np.isfinite(z_hat).all():
            raise L1InputError("L1: the state predictor diverged (non-finite ẑ)")
        sigma = self._G_inv(x) @ (self._gain * (x[Z_ROWS] - z_hat))  # eq. (9)
        sigma = project_box(sigma, self._bound)
        u_l1 = lowpass_step(np.asarray(state.u_l1), sigma[:MATCHED_DIM], self._decay)
        return L1State(
            z_hat=_frozen(z_hat),
            sigma_hat=_frozen(sigma),
            u_l1=_frozen(u_l1),
            initialized=True,
            x_prev=_frozen(x),
        )

    def d_hat(self, state: L1State, x: ArrayLike) -> Array:
        """Eq. (10): ``[f_σ (3, world m/s²), m_σ (3, body rad/s²)] = G(x) σ̂`` for the Int variant.

        These are the v̇ and ω̇ rows of d̂ in eq. (11); the MPC holds them over its horizon.
        """
        return self._G(self._measurement(x)) @ state.sigma_hat

    def d_hat_filtered(self, state: L1State, x: ArrayLike) -> Array:
        """``G(x) [F σ̂_m; σ̂_um] = G(x) [−u_L1; σ̂_um]``: eq. (10) with the matched channels
        through the low-pass filter of eq. (13) (the unmatched ones have no filter). With the
        identity filter it equals :meth:`d_hat`."""
        sigma = np.concatenate([-np.asarray(state.u_l1), state.sigma_hat[MATCHED_DIM:]])
        return self._G(self._measurement(x)) @ sigma

    @staticmethod
    def uninitialized_state() -> L1State:
        """The state before the first measurement (Algorithms 1-2, line 1)."""
        return L1State.uninitialized()

    def _rhs_hold(self, state: L1State, x: Array, u: Array, u_res: Array) -> Derivative:
        """Eq. (6) with R, ω, z and the residual of ``x_{k−1}`` held over the step."""
        z_prev = state.x_prev[Z_ROWS]
        forcing = self._z_dynamics(state.x_prev, u, u_res)
        forcing = forcing + self._G(state.x_prev) @ state.sigma_hat
        a = self._a

        def rhs(_t: float, z_hat: Array) -> Array:
            return forcing + a * (z_hat - z_prev)

        return rhs

    def _rhs_interpolate(self, state: L1State, x: Array, u: Array, u_res: Array) -> Derivative:
        """Eq. (6) along the straight line from ``x_{k−1}`` to ``x_k`` (quaternion renormalised).

        The measured terms do not depend on ẑ, so they are evaluated for all Dormand–Prince
        stage times in one batched call of the nominal model; a time off those nodes (another
        integrator) falls back to a direct evaluation.
        """
        x_prev = state.x_prev
        x_end = x.copy()
        if float(np.dot(x_prev[QUAT], x_end[QUAT])) < 0.0:
            x_end[QUAT] = -x_end[QUAT]  # same rotation; avoids interpolating through q = 0
        dx = x_end - x_prev
        sigma, a, T = np.asarray(state.sigma_hat), self._a, self.sample_time_s

        def measured_terms(xs: Array) -> Array:
            """Everything in eq. (6) but ``A ẑ``, for states ``xs`` (n, 13)."""
            xs[:, QUAT] /= np.linalg.norm(xs[:, QUAT], axis=1, keepdims=True)
            f = quadrotor_xdot(xs, u, self.nominal, NUMPY)[:, Z_ROWS]
            if self.residual_z is not None:
                f = f + _residual_rows(self.residual_z, self.residual_batched, xs, u_res, FULL_DIM)
            f[:, 0:3] += _rotate(xs[:, QUAT], sigma[[4, 5, 0]]) / self._mass  # G σ̂, v rows
            f[:, 3:6] += sigma[1:4] / self._inertia  # G σ̂, ω rows
            return f - a * xs[:, Z_ROWS]

        times = _DP5_NODES * T
        table = dict(
            zip(times.tolist(), measured_terms(x_prev + _DP5_NODES[:, None] * dx), strict=True)
        )

        def rhs(t: float, z_hat: Array) -> Array:
            row = table.get(t)
            if row is None:
                row = measured_terms((x_prev + (t / T) * dx)[None, :])[0]
            return row + a * z_hat

        return rhs

    def _measurement(self, x: ArrayLike) -> Array:
        x = _finite_vector("state x", x, STATE_DIM)
        norm = float(np.linalg.norm(x[QUAT]))
        if abs(norm - 1.0) > _QUAT_NORM_TOL:
            raise L1InputError(f"L1: quaternion of x has norm {norm:.4f}, expected 1")
        if norm != 1.0:
            x = x.copy()
            x[QUAT] /= norm
        return x


_FULL_PREDICTORS: dict[str, Callable[[L1Adaptive, L1State, Array, Array, Array], Derivative]] = {
    "hold": L1Adaptive._rhs_hold,
    "interpolate": L1Adaptive._rhs_interpolate,
}
"""How the predictor's measured terms vary over a step (``L1Config.predictor_inputs``)."""


# --------------------------------------------------------------------------- translational form


@plain_dataclass(frozen=True)
class L1TranslationalState:
    """State of the translational L1 module after step ``k`` (read-only arrays)."""

    z_hat: Array
    """Predicted velocity v̂(k), world ENU, m/s (3)."""
    sigma_hat: Array
    """σ̂(k) after projection: unmodelled world acceleration, m/s² (3)."""
    u_l1: Array
    """u_L1(k) = −F σ̂ (eq. 13): world acceleration to add to the setpoint, m/s² (3)."""
    initialized: bool
    """False for :meth:`L1TranslationalState.uninitialized`; the next step only sets v̂ ← v."""
    v_prev: Array
    """Measured velocity v(k), world m/s, where the predictor's z starts on [k, k+1]."""
    x_prev: Array | None
    """``[p, v]`` (6) at step k for the residual, or None when there is no residual."""

    @staticmethod
    def uninitialized() -> L1TranslationalState:
        zeros = _frozen(np.zeros(TRANSLATIONAL_DIM))
        return L1TranslationalState(zeros, zeros, zeros, False, zeros, None)


class L1Translational(_IntEstimate):
    """The ground station's L1 module on ``z = v`` (Sec. IV-B): A = −2I, per-axis filters.

    Predictor (eq. 6 with the onboard controller's model ``v̇ = a``, ``G = I``):
    ``v̂̇ = a + d_θ,v(x, a) + σ̂ + A (v̂ − v)``; law (eq. 9) ``σ̂ = (e^{AT} − I)⁻¹ A e^{AT} (v − v̂)``;
    ``u_L1 = −F σ̂`` per axis (eq. 13). All three axes are matched: the acceleration setpoint
    acts on each directly.

    ``residual_z(x6, a) -> (3,)``: the v̇ rows of the KNODE residual on state ``[p, v]`` and
    input ``a`` (layout ``KnodeLayout(hidden=4, n_in=9, n_out=6)``), without σ̂;
    ``residual_batched`` as in :class:`L1Adaptive` (``x (n, 6) -> (n, 3)``).
    """

    def __init__(
        self,
        config: L1Config,
        sample_time_s: float,
        residual_z: ResidualZ | None = None,
        *,
        residual_batched: bool = False,
    ) -> None:
        _check_config(config, TRANSLATIONAL_DIM, "L1Translational")
        self.config = config
        self.sample_time_s = _check_sample_time(sample_time_s)
        self.residual_z = residual_z
        self.residual_batched = residual_batched
        T = self.sample_time_s
        self._a = np.asarray(config.a_diag, dtype=float)
        self._gain = adaptation_gain(self._a, T)
        self._dp5 = LinearDopri5(self._a, T)
        self._decay = (
            None if config.cutoff_radps is None else np.exp(-np.asarray(config.cutoff_radps) * T)
        )
        self._bound = None if config.sigma_bound is None else np.asarray(config.sigma_bound)

    @property
    def adaptation_gain(self) -> Array:
        """Diagonal of ``(e^{AT} − I)⁻¹ A e^{AT}`` (eq. 9), 1/s."""
        return self._gain.copy()

    def _split(self, name: str, x: ArrayLike) -> tuple[Array, Array | None]:
        """(v, x6) from a velocity (3) or a ``[p, v]`` state (6)."""
        arr = np.asarray(x, dtype=float)
        if arr.shape == (2 * TRANSLATIONAL_DIM,):
            x6 = _finite_vector(name, arr, 2 * TRANSLATIONAL_DIM)
            return x6[3:6], x6
        return _finite_vector(name, arr, TRANSLATIONAL_DIM), None

    def _held_x(self, v: Array, x6: Array | None) -> Array | None:
        if self.residual_z is None:
            return None
        if x6 is None:
            raise L1InputError("L1: a residual needs the [p, v] state (6), not only v")
        return _frozen(x6)

    def initial_state(self, x: ArrayLike) -> L1TranslationalState:
        """``v̂ ← v`` from ``[p, v]`` (6) or ``v`` (3); σ̂ and u_L1 start at zero."""
        v, x6 = self._split("x", x)
        zeros = _frozen(np.zeros(TRANSLATIONAL_DIM))
        return L1TranslationalState(_frozen(v), zeros, zeros, True, _frozen(v), self._held_x(v, x6))

    def step(
        self,
        state: L1TranslationalState,
        v_meas: ArrayLike,
        a_applied: ArrayLike,
        x_for_residual: ArrayLike | None = None,
        *,
        u_baseline: ArrayLike | None = None,
    ) -> L1TranslationalState:
        """One step: predictor ``k−1 → k`` (RK5), σ̂(k) (eq. 9), u_L1(k) (eq. 13).

        ``v_meas``: velocity at k, world m/s; ``a_applied``: the acceleration setpoint sent
        over ``[k−1, k]`` (baseline + u_L1), world m/s²; ``x_for_residual``: ``[p, v]`` at k,
        needed when there is a residual; ``u_baseline``: the baseline part of ``a_applied``
        (default ``a_applied``), where the residual is evaluated if ``config.residual_input``
        is "baseline".
        """
        v, x6 = self._split("v_meas", v_meas)
        a_in = _finite_vector("a_applied", a_applied, TRANSLATIONAL_DIM)
        a_res = _residual_input(self.config, a_in, u_baseline, TRANSLATIONAL_DIM)
        if x_for_residual is not None:
            x6 = _finite_vector("x_for_residual", x_for_residual, 2 * TRANSLATIONAL_DIM)
        if not state.initialized:
            return self.initial_state(v if x6 is None else x6)
        x_now = self._held_x(v, x6)
        v_prev, a = state.v_prev, self._a
        forcing = a_in + state.sigma_hat
        # v̂̇ = r(t) + A v̂ with r everything but A v̂: linear in v̂ with a diagonal A, so the
        # Dormand–Prince step is taken in closed form from r at its stage times.
        z0 = np.asarray(state.z_hat)
        if self.config.predictor_inputs == "hold":
            if self.residual_z is not None:
                forcing = forcing + self._residual(state.x_prev, a_res)
            z_hat = self._dp5.step_constant(z0, forcing - a * v_prev)
        else:  # "interpolate": v (and [p, v] for the residual) along the line k−1 → k
            s = _DP5_NODES[:, None]
            r = forcing - a * (v_prev + s * (v - v_prev))
            if x_now is not None:
                xs = state.x_prev + s * (x_now - state.x_prev)
                r = r + _residual_rows(
                    self.residual_z, self.residual_batched, xs, a_res, TRANSLATIONAL_DIM
                )
            z_hat = self._dp5.step(z0, r)
        if not np.isfinite(z_hat).all():
            raise L1InputError("L1: the state predictor diverged (non-finite v̂)")
        sigma = project_box(self._gain * (v - z_hat), self._bound)  # eq. (9), G = I
        u_l1 = lowpass_step(np.asarray(state.u_l1), sigma, self._decay)
        return L1TranslationalState(
            z_hat=_frozen(z_hat),
            sigma_hat=_frozen(sigma),
            u_l1=_frozen(u_l1),
            initialized=True,
            v_prev=_frozen(v),
            x_prev=x_now,
        )

    def _residual(self, x6: Array, a_in: Array) -> Array:
        return _residual_rows(
            self.residual_z, self.residual_batched, x6[None, :], a_in, TRANSLATIONAL_DIM
        )[0]

    def d_hat(self, state: L1TranslationalState, x: ArrayLike | None = None) -> Array:
        """Eq. (10) with G = I: the estimated world acceleration σ̂, m/s² (``x`` is unused)."""
        return np.array(state.sigma_hat)

    def d_hat_filtered(self, state: L1TranslationalState, x: ArrayLike | None = None) -> Array:
        """The filtered estimate ``F σ̂ = −u_L1`` (eq. 13), world m/s² (``x`` is unused): every
        axis is matched, so the filter acts on all three."""
        return -np.asarray(state.u_l1)

    @staticmethod
    def uninitialized_state() -> L1TranslationalState:
        """The state before the first measurement (Algorithms 1-2, line 1)."""
        return L1TranslationalState.uninitialized()
