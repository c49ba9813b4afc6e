"""Beyond the paper: the composite-learning NN + DO on the translational loop (issue 7).

The paper's controller acts on xi = [z, phi, theta, psi]; x and y get a plain PD guidance, which
is where its Table 3 error comes from (uncompensated rotor drag, docs/paper_corrections.md).  The method is made
for any second-order system, so we apply it to the horizontal position as well:

    p_ddot = v + Delta_t(p_dot, v) + D_t(t),   p = (x, y)  (z stays in the inner loop)

with v the horizontal acceleration commanded to the attitude loop after the tilt clamp: eq 16
with F = 0 and B = I (the state observer of eq 22 integrates the command filter's output, the
acceleration the attitude loop is actually given).  :class:`TranslationalModel` is that plant
model for the generic
:class:`~flightctl.control.ndo.CompositeLearningNdo` (a second instance with its own gains and
network); its ``saturate`` is the tilt clamp, so adaptation freezes while the clamp acts.  The
command of eq 25 becomes

    a_des = a_ref - lam1 e_dot - lam2 e - k1 s - Delta_hat - D_hat.

Between this loop and the stiff attitude loop (k1 = 200) sits :class:`CommandFilter`, a critically
damped second-order filter on the clamped command whose rate and acceleration are the jerk and
snap fed to the attitude references' derivatives (eq 32-33 as corrected) in place of the
reference's.  Bandwidths are separated by about 2.5-3 per stage: position (lam1, lam2) about
2 rad/s, the learning loop (k1) 7.5, the filter 20, the attitude loop about 50.  The declared
gains (TRN_ parameters, flightctl/param_decls.py) are our tuning; README "Beyond the paper"
gives the measurements behind them.

Hot path: plain floats on 2-vectors; numpy only in the generic class's ELM and W update.
"""
from __future__ import annotations

import math

from flightctl.constants import GRAVITY_MPS2

MIN_VERTICAL_FRACTION = 0.1  # as the guidance: the vertical specific force never below 0.1 g


def vertical_specific_force(vertical_acceleration: float) -> float:
    """a_z + g (m/s^2), kept at or above 0.1 g as the guidance keeps it."""
    return max(vertical_acceleration + GRAVITY_MPS2, MIN_VERTICAL_FRACTION * GRAVITY_MPS2)


def horizontal_limit(vertical_acceleration: float, tilt_max: float) -> float:
    """Largest horizontal acceleration (m/s^2) the tilt limit reaches at a vertical acceleration
    a_z (m/s^2): (a_z + g) tan(tilt_max), the same clamp as the guidance's."""
    return vertical_specific_force(vertical_acceleration) * math.tan(tilt_max)


class TranslationalModel:
    """Eq 16 for p = (x, y): F = 0 and B u = the acceleration the attitude loop is given.

    u is the commanded horizontal acceleration (m/s^2).  ``saturate`` is the tilt clamp: the
    command's magnitude is limited to ``limit`` (m/s^2, set each step from the vertical reference
    with :func:`horizontal_limit`), keeping its direction.  ``apply_input`` (B u, what the state
    observer of eq 22 integrates) is the command filter's output for this step, not u itself: the
    filter is known dynamics between this loop and the attitude loop, so the observer models it
    and the disturbance observer estimates the plant's disturbance only, instead of also chasing
    the filter's lag through its own feedback (which limits k4 to a few rad/s and amplifies the
    process noise).  Without a started filter B = I.  ``solve_input`` is B^-1 for the static
    part (u = v): the lag is left to the filter's bandwidth margin.

    The network sees the velocity only (rotor drag is c T/m times the air-relative velocity,
    eq 11, and T/m stays near g).  The previous command as a further input (as the inner loop
    has it) made a first version, whose observer integrated the unfiltered command, diverge;
    with this observer it is harmless but measured no better.
    """

    network_input_scale = (2.0, 2.0)  # v_x, v_y [m/s]
    network_uses_rate = True

    def __init__(self, command_filter: "CommandFilter | None" = None, tilt_max: float = 0.6):
        self.command_filter = command_filter
        self.limit = horizontal_limit(0.0, tilt_max)

    @staticmethod
    def trim_input() -> tuple[float, float]:
        return (0.0, 0.0)

    @staticmethod
    def drift(xi, xi_dot) -> list[float]:
        return [0.0, 0.0]

    def apply_input(self, xi, u) -> list[float]:
        f = self.command_filter
        if f is None or not f.started:
            return [u[0], u[1]]
        return [f.ax, f.ay]  # what the filter gives the attitude loop over this step

    @staticmethod
    def solve_input(xi, v) -> list[float]:
        return [v[0], v[1]]

    def saturate(self, u) -> tuple[list[float], bool]:
        """The tilt clamp on the magnitude; a non-finite request becomes 0 (and counts as clamped)."""
        ax, ay = u[0], u[1]
        norm = math.hypot(ax, ay)
        if not math.isfinite(norm):
            return [0.0, 0.0], True
        if norm > self.limit:
            k = self.limit / norm
            return [ax * k, ay * k], True
        return [ax, ay], False

    @staticmethod
    def network_inputs(xi, u_prev, xi_dot) -> list[float]:
        return [xi_dot[0], xi_dot[1]]


class CommandFilter:
    """Critically damped second-order filter on the horizontal acceleration command, 2 axes:

        a_ddot = wn^2 (a_cmd - a) - 2 wn a_dot

    :meth:`step` returns the filter's state at the current time, the filtered acceleration a,
    its rate a_dot (the jerk fed to eq 32) and its acceleration a_ddot toward this step's command
    (the snap fed to eq 33), then advances the state by dt (semi-implicit Euler).  So the
    attitude loop is given a over the coming step, which is what the translational observer
    integrates (:class:`TranslationalModel`).  The state never leaves the disc |a| <= limit: it
    is projected onto it and the outward part of its rate removed.  ``reset(a, a_dot)`` starts
    it there (a trim start has no transient); an unstarted filter starts on its first command.
    """

    def __init__(self, bandwidth: float):
        self.set_bandwidth(bandwidth)
        self.reset()

    def set_bandwidth(self, bandwidth: float) -> None:
        if not (math.isfinite(bandwidth) and bandwidth > 0.0):
            raise ValueError(f"filter bandwidth must be finite and > 0, got {bandwidth!r}")
        self.bandwidth = float(bandwidth)
        self._wn2 = self.bandwidth * self.bandwidth
        self._2wn = 2.0 * self.bandwidth

    def reset(self, acceleration=None, rate=(0.0, 0.0)) -> None:
        self.started = acceleration is not None
        self.ax, self.ay = (acceleration if self.started else (0.0, 0.0))
        self.jx, self.jy = rate

    def step(self, command, limit: float, dt: float):
        """((a_x, a_y), (j_x, j_y), (s_x, s_y)) now, toward ``command`` (m/s^2); then advance
        by dt within ``limit`` (m/s^2, > 0)."""
        cx, cy = command[0], command[1]
        if not self.started:
            self.reset(_within(cx, cy, limit), (self.jx, self.jy))
        ax, ay, jx, jy = self.ax, self.ay, self.jx, self.jy
        wn2, two_wn = self._wn2, self._2wn
        sx = wn2 * (cx - ax) - two_wn * jx
        sy = wn2 * (cy - ay) - two_wn * jy
        out = ((ax, ay), (jx, jy), (sx, sy))
        jx += dt * sx                                    # semi-implicit Euler
        jy += dt * sy
        ax += dt * jx
        ay += dt * jy
        norm = math.hypot(ax, ay)
        if norm > limit:                                 # project onto the reachable disc
            k = limit / norm
            ax, ay = ax * k, ay * k
            nx, ny = ax / limit, ay / limit
            outward = jx * nx + jy * ny
            if outward > 0.0:
                jx, jy = jx - outward * nx, jy - outward * ny
        self.ax, self.ay, self.jx, self.jy = ax, ay, jx, jy
        return out

    def is_finite(self) -> bool:
        return math.isfinite(self.ax + self.ay + self.jx + self.jy)  # a NaN or an inf makes the sum so


def _within(ax: float, ay: float, limit: float) -> tuple[float, float]:
    norm = math.hypot(ax, ay)
    if norm > limit:
        return ax * limit / norm, ay * limit / norm
    return ax, ay
