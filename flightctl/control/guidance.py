"""Guidance loop (section 3.1): horizontal PD with feed-forward -> attitude references.

The attitude from the commanded acceleration and its derivatives (eq 31-33 as corrected in
docs/paper_corrections.md) are flightctl.flatness; this module adds the loop:
- eq 32-33 are driven by the reference's analytic jerk and snap (feed-forward);
- the PD acts on x and y with the reference acceleration fed forward: a = a_ref - kd e_dot - kp e.
- the commanded tilt is clamped (horizontal acceleration limited to (a_z + g) tan(tilt_max)).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from flightctl.constants import GRAVITY_MPS2
from flightctl.flatness import attitude_with_trig, derivatives_with_trig

from .types import AttitudeReference


@dataclass(frozen=True)
class GuidanceGains:
    kp: float = 4.0           # 1/s^2, on x and y
    kd: float = 4.0           # 1/s
    tilt_max: float = 0.6     # rad
    feedforward: bool = True  # reference acceleration, jerk and snap fed forward


class Guidance:
    """Position reference + measured position/velocity -> attitude/altitude reference."""

    def __init__(self, gains: GuidanceGains):
        self.gains = gains

    def update(self, reference, position, velocity, psi: float) -> AttitudeReference:
        g = self.gains
        ff = 1.0 if g.feedforward else 0.0
        acc_ref = reference.acceleration
        ax = ff * acc_ref[0] - g.kd * (velocity[0] - reference.velocity[0]) \
            - g.kp * (position[0] - reference.position[0])
        ay = ff * acc_ref[1] - g.kd * (velocity[1] - reference.velocity[1]) \
            - g.kp * (position[1] - reference.position[1])
        az = acc_ref[2]
        vertical = max(az + GRAVITY_MPS2, 0.1 * GRAVITY_MPS2)
        horizontal_max = vertical * math.tan(g.tilt_max)
        horizontal = math.hypot(ax, ay)
        clamped = horizontal > horizontal_max
        if clamped:
            ax *= horizontal_max / horizontal
            ay *= horizontal_max / horizontal
        if g.feedforward and not clamped:
            jerk, snap = reference.jerk, reference.snap
        else:
            jerk = snap = None
        return attitude_reference(reference, ax, ay, vertical, psi, jerk, snap, clamped)


def attitude_reference(reference, ax: float, ay: float, vertical: float, psi: float,
                       jerk=None, snap=None, clamped: bool = False) -> AttitudeReference:
    """The inner loop's reference for a horizontal acceleration (ax, ay) and a vertical specific
    force ``vertical`` = a_z + g (m/s^2): angles by the corrected eq 31, their rates and
    accelerations by eq 32-33 from ``jerk`` and ``snap`` (x, y; m/s^3, m/s^4), or zero when
    they are None; z, psi and their derivatives from the trajectory ``reference``.

    The guidance PD feeds the reference's jerk and snap; the translational loop
    (flightctl.control.translational) feeds its command filter's."""
    thrust_per_mass = math.sqrt(ax * ax + ay * ay + vertical * vertical)  # T/m = |a + g e3|
    phi, theta, sphi, cphi, sth, cth = attitude_with_trig(ax, ay, thrust_per_mass, psi)
    if jerk is not None:
        dphi, dtheta, ddphi, ddtheta = derivatives_with_trig(sphi, cphi, sth, cth, jerk, snap,
                                                              thrust_per_mass)
    else:
        dphi = dtheta = ddphi = ddtheta = 0.0
    p = reference.position
    v = reference.velocity
    acc_ref = reference.acceleration
    return AttitudeReference(
        xi=(p[2], phi, theta, reference.yaw),
        xi_dot=(v[2], dphi, dtheta, reference.yaw_rate),
        xi_ddot=(acc_ref[2], ddphi, ddtheta, reference.yaw_acceleration),
        acceleration=(ax, ay, acc_ref[2]),
        thrust_per_mass=thrust_per_mass,
        tilt_clamped=clamped)
