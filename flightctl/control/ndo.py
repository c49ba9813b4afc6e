"""Composite-learning neural controller with disturbance observer for any second-order system.

    xi_ddot = F(xi, xi_dot) + B(xi) u + Delta(xi, u) + D(t)                          (eq 16)

The class is generic in F, B and the dimension n: a *plant model* object supplies them (the
quadrotor's attitude/altitude model here, the translational loop later).  Per control step, with
e = xi - xi_des and e_D = xi_hat - xi:

    s   = e_dot   + lam1 e   + lam2 int(e)                                            (eq 17)
    s_D = e_D_dot + lam1 e_D + lam2 int(e_D)                                          (eq 21)
    Delta_hat = W^T mu(xi, u_prev)                                                    (eq 23)
    D_hat     = eta - k4 s_D                                                          (eq 29)
    u = B^-1 [xi_ddot_des - lam1 e_dot - lam2 e - k1 s - F - Delta_hat - D_hat]       (eq 25)
    xi_hat_ddot = F + B u + Delta_hat + D_hat - k1 s_D - lam1 e_D_dot - lam2 e_D      (eq 22)
    W_dot   = Gamma [mu (k2 s - k3 s_D)^T - sigma_W W]                                (eq 26)
    eta_dot = k2 s - k3 s_D - k4 k1 s_D                                               (eq 28)

Eq 27 is printed without its dot; eq 28-29 differentiate to the corrected eq 27 (docs/paper_corrections.md).
States integrate with explicit Euler at the control rate (stable for k1 dt <= about 1.2).
Adaptation (W, eta) and the tracking integral freeze while the actuators saturate; the weight
norm is bounded by projection.  All memory lives here and ``reset()`` clears it on purpose.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .elm import ExtremeLearningMachine


@dataclass(frozen=True)
class NdoGains:
    """Gains of eq 17-29, one entry per channel (the paper's scalars are repeated)."""

    lambda1: tuple[float, ...]
    lambda2: tuple[float, ...]
    k1: tuple[float, ...]
    k2: tuple[float, ...]
    k3: tuple[float, ...]
    k4: tuple[float, ...]
    gamma: float = 60.0
    sigma_w: float = 0.001
    weight_norm_max: float = 100.0
    use_nn: bool = True          # Delta_hat (eq 23, 26)
    use_do: bool = True          # D_hat (eq 28-29)
    use_composite: bool = True   # the k3 s_D terms of eq 26 and 28
    use_integral: bool = True    # the lam2 int(e) term of s (off: a PD-type law)
    freeze_on_saturation: bool = True

    def __post_init__(self) -> None:
        n = len(self.lambda1)
        for name in ("lambda1", "lambda2", "k1", "k2", "k3", "k4"):
            values = getattr(self, name)
            if len(values) != n:
                raise ValueError(f"gain {name} has {len(values)} entries, expected {n}")
            if not all(math.isfinite(v) and v >= 0.0 for v in values):
                raise ValueError(f"gain {name} must be finite and >= 0: {values!r}")
        for name in ("gamma", "sigma_w", "weight_norm_max"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"gain {name} must be finite and >= 0: {value!r}")


@dataclass
class NdoStatus:
    """What one step computed (for logs, telemetry and plots); filled in place."""

    error: list = field(default_factory=list)             # e
    filtered_error: list = field(default_factory=list)    # s
    observer_error: list = field(default_factory=list)    # e_D
    filtered_observer_error: list = field(default_factory=list)  # s_D
    nn_estimate: list = field(default_factory=list)       # Delta_hat
    disturbance_estimate: list = field(default_factory=list)  # D_hat
    weight_norm: float = 0.0
    saturated: bool = False
    frozen: bool = False


class CompositeLearningNdo:
    """The paper's controller for an n-dimensional second-order system.

    ``model`` provides ``drift(xi, xi_dot) -> F``, ``apply_input(xi, u) -> B u``,
    ``solve_input(xi, v) -> u`` (u = B^-1 v), ``saturate(u) -> (u_applied, saturated)`` and
    ``network_inputs(xi, u_prev) -> list`` with ``network_input_scale``.  A model whose network
    needs the rate as well (the translational loop's drag depends on velocity) sets the class
    attribute ``network_uses_rate = True`` and gets ``network_inputs(xi, u_prev, xi_dot)``.
    """

    def __init__(self, model, gains: NdoGains, n_hidden: int = 20, seed: int = 0):
        self.model = model
        self._network_uses_rate = bool(getattr(model, "network_uses_rate", False))
        self.n = len(gains.lambda1)
        inputs = len(model.network_input_scale)
        self.network = ExtremeLearningMachine(inputs, n_hidden, model.network_input_scale, seed)
        self.set_gains(gains)
        self.status = NdoStatus()
        self.reset()

    def set_gains(self, gains: NdoGains) -> None:
        """Take new gains; derived products are computed here once, not on every step."""
        if len(gains.lambda1) != self.n:
            raise ValueError(f"gains are for {len(gains.lambda1)} channels, controller has {self.n}")
        self.gains = gains
        g = gains
        zero = (0.0,) * self.n
        lam2_int = tuple(g.lambda2) if g.use_integral else zero
        k3 = tuple(g.k3) if g.use_composite else zero
        # per channel, in the order the two loops of step() read them
        self._filter_gains = tuple(zip(g.lambda1, g.lambda2, lam2_int, g.k4))
        self._observer_gains = tuple(zip(g.lambda1, g.lambda2, g.k1, g.k2, k3,
                                         (a * b for a, b in zip(g.k4, g.k1))))

    def reset(self, xi=None, xi_dot=None, u_prev=None) -> None:
        """Clear all memory; the observer starts on the measured state (trim), W and eta at zero."""
        n = self.n
        self.xi_hat = list(xi) if xi is not None else [0.0] * n
        self.xi_hat_dot = list(xi_dot) if xi_dot is not None else [0.0] * n
        self.error_integral = [0.0] * n
        self.observer_error_integral = [0.0] * n
        self.weights = np.zeros((self.network.n_hidden, n))
        self._weights_flat = self.weights.reshape(-1)  # a view, for the norm
        self._drive_row = np.zeros((1, n))
        self.eta = [0.0] * n
        self.u_prev = list(u_prev) if u_prev is not None else list(self.model.trim_input())
        self._initialised = xi is not None
        self.finite = True

    def step(self, xi, xi_dot, xi_des, xi_dot_des, xi_ddot_des, dt: float,
             freeze: bool = False) -> list[float]:
        """One control step: returns the applied (saturated) input u; advances all states by dt.

        ``freeze`` holds the adaptation (W, eta, int(e)) for this step as the model's own
        saturation does, for a limit the model cannot see (an outer loop while the inner loop's
        actuators saturate); like saturation it acts only with ``freeze_on_saturation``.

        Hot path (issue 5): two passes over the channels (before and after the input), plain
        floats, numpy only for the network's h x n products."""
        g = self.gains
        model = self.model
        if not self._initialised:
            self.reset(xi, xi_dot, self.u_prev)
        use_do = g.use_do
        # channel by channel: errors, filtered errors and the disturbance estimate
        e, e_dot, s, e_d, e_d_dot, s_d, d_hat = [], [], [], [], [], [], []
        for x, x_dot, x_des, x_dot_des, x_hat, x_hat_dot, e_int, e_d_int, eta, (l1, l2, l2_int, k4) \
                in zip(xi, xi_dot, xi_des, xi_dot_des, self.xi_hat, self.xi_hat_dot,
                       self.error_integral, self.observer_error_integral, self.eta, self._filter_gains):
            ei, ei_dot = x - x_des, x_dot - x_dot_des                        # eq 18
            edi, edi_dot = x_hat - x, x_hat_dot - x_dot                      # eq 20
            si = ei_dot + l1 * ei + l2_int * e_int                          # eq 17
            sdi = edi_dot + l1 * edi + l2 * e_d_int                         # eq 21
            e.append(ei), e_dot.append(ei_dot), s.append(si)
            e_d.append(edi), e_d_dot.append(edi_dot), s_d.append(sdi)
            d_hat.append(eta - k4 * sdi if use_do else 0.0)                  # eq 29

        if g.use_nn:
            mu = self.network.features(
                model.network_inputs(xi, self.u_prev, xi_dot) if self._network_uses_rate
                else model.network_inputs(xi, self.u_prev))
            delta_hat = mu.dot(self.weights).tolist()                        # eq 23
        else:
            mu = None
            delta_hat = [0.0] * self.n

        drift = model.drift(xi, xi_dot)
        v = [a - l1 * ed - l2 * x - k1 * ss - f - dn - dd                    # eq 25, B^-1 below
             for a, (l1, l2, _, _), ed, x, k1, ss, f, dn, dd
             in zip(xi_ddot_des, self._filter_gains, e_dot, e, g.k1, s, drift, delta_hat, d_hat)]
        u, saturated = model.saturate(model.solve_input(xi, v))

        # the second-order state observer, eq 22, driven by the input actually applied; Euler
        frozen = (saturated or freeze) and g.freeze_on_saturation
        adapt_do = use_do and not frozen
        xi_hat, xi_hat_dot, e_d_int, drive = [], [], [], []
        eta_new = [] if adapt_do else self.eta
        for x_hat, x_hat_dot, ed_int, f, bu, dn, dd, sdi, edi, edi_dot, si, eta, \
                (l1, l2, k1, k2, k3, k4k1) \
                in zip(self.xi_hat, self.xi_hat_dot, self.observer_error_integral, drift,
                       model.apply_input(xi, u), delta_hat, d_hat, s_d, e_d, e_d_dot, s, self.eta,
                       self._observer_gains):
            x_hat_ddot = f + bu + dn + dd - k1 * sdi - l1 * edi_dot - l2 * edi  # eq 22
            xi_hat.append(x_hat + dt * x_hat_dot)
            xi_hat_dot.append(x_hat_dot + dt * x_hat_ddot)
            e_d_int.append(ed_int + dt * edi)
            di = k2 * si - k3 * sdi                                          # eq 26, 28 drive
            drive.append(di)
            if adapt_do:
                eta_new.append(eta + dt * (di - k4k1 * sdi))                 # eq 28
        self.xi_hat, self.xi_hat_dot, self.observer_error_integral = xi_hat, xi_hat_dot, e_d_int
        self.eta = eta_new

        norm = 0.0
        if not frozen:  # adaptation and the tracking integral hold while the rotors saturate
            self.error_integral = [i + dt * x for i, x in zip(self.error_integral, e)]
            if g.use_nn:
                # eq 26, Euler: W += dt Gamma (mu drive^T - sigma_W W), as a decay then a rank-1 add
                w = self.weights
                rate = dt * g.gamma
                row = self._drive_row
                row[0] = [rate * d for d in drive]
                w *= 1.0 - rate * g.sigma_w
                w += mu.reshape(-1, 1).dot(row)  # the outer product as a (h x 1)(1 x n) product
                flat = self._weights_flat
                norm = math.sqrt(flat.dot(flat))
                if norm > g.weight_norm_max:
                    w *= g.weight_norm_max / norm
        self.u_prev = u
        # every state finite (state_is_finite), from sums at hand: v (eq 25) holds this step's
        # Delta_hat = W^T mu (mu > 0: finite exactly when W is) and D_hat (eta, the observer);
        # then the states as updated, and the weights' norm when they were updated
        self.finite = math.isfinite(sum(v) + sum(xi_hat) + sum(xi_hat_dot) + sum(e_d_int) + sum(self.eta)
                                     + sum(self.error_integral) + norm)

        st = self.status
        st.error, st.filtered_error = e, s
        st.observer_error, st.filtered_observer_error = e_d, s_d
        st.nn_estimate, st.disturbance_estimate = delta_hat, d_hat
        st.saturated, st.frozen = saturated, frozen
        return u

    def weight_norm(self) -> float:
        flat = self._weights_flat
        return math.sqrt(float(flat.dot(flat)))

    def state_is_finite(self) -> bool:
        """:attr:`finite`: every state a finite number, as the last step found them (a NaN or an
        inf anywhere makes a sum non-finite; computed in :meth:`step` from what it sums anyway,
        so the check costs nothing per step).  A state changed from outside between steps shows
        in the next step's eq 25 (every state reaches it), which then reports it."""
        return self.finite
