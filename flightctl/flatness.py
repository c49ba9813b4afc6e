"""Differential flatness of the quadrotor: attitude from a commanded acceleration, and its rates.

Shared by the controller's guidance (flightctl.control.guidance, which turns the position loop's
acceleration into attitude references) and by the vehicle emulator's trim start (sim_bridge, which
puts the vehicle in trim on a reference: the attitude and attitude rates that fly it with zero
error).  Pure math on floats.

docs/paper_corrections.md corrects the printed equations:
- eq 30-31: invert eq 1 instead; with M = [[cos psi, sin psi], [sin psi, -cos psi]] (its own
  inverse), [cos(phi_d) sin(theta_d), sin(phi_d)] = (m / T) M [a_x, a_y];
- T = m |a_des + g e3| from the commanded acceleration (not the last commanded thrust);
- eq 32-33: re-derived from the corrected eq 31 with T held constant and psi = 0, the duplicate
  theta_dot^2 term dropped, driven by the jerk and snap of the commanded acceleration.
"""
from __future__ import annotations

import math


def attitude_from_acceleration(ax: float, ay: float, thrust_per_mass: float, psi: float):
    """Corrected eq 31: phi_d, theta_d (rad) from a horizontal acceleration (m/s^2, NWU) at total
    thrust per mass T/m (m/s^2) and yaw psi (rad)."""
    return attitude_with_trig(ax, ay, thrust_per_mass, psi)[:2]


def attitude_with_trig(ax: float, ay: float, thrust_per_mass: float, psi: float):
    """Corrected eq 31, with the sines and cosines eq 32-33 reuse: (phi, theta, s_phi, c_phi,
    s_theta, c_theta).  Both angles are in [-pi/2, pi/2], so their cosines are >= 0."""
    cpsi, spsi = math.cos(psi), math.sin(psi)
    k = 1.0 / thrust_per_mass
    sphi = k * (spsi * ax - cpsi * ay)                 # second row of (m/T) M a
    sphi = -1.0 if sphi < -1.0 else (1.0 if sphi > 1.0 else sphi)
    cphi = math.sqrt(1.0 - sphi * sphi)
    cphi_stheta = k * (cpsi * ax + spsi * ay)          # first row
    stheta = cphi_stheta / cphi if cphi > 0.0 else math.copysign(1.0, cphi_stheta)
    stheta = -1.0 if stheta < -1.0 else (1.0 if stheta > 1.0 else stheta)
    return (math.asin(sphi), math.asin(stheta), sphi, cphi, stheta, math.sqrt(1.0 - stheta * stheta))


def attitude_reference_derivatives(phi: float, theta: float, jerk, snap, thrust_per_mass: float):
    """Eq 32-33 re-derived (psi = 0, T constant): Euler-angle rates and accelerations.

    From sin(phi) = -(m/T) a_y and cos(phi) sin(theta) = (m/T) a_x:
      phi_dot   = -(m/T) j_y / c_phi
      theta_dot = ((m/T) j_x + s_phi s_theta phi_dot) / (c_phi c_theta)
      phi_ddot  = (-(m/T) s_y + s_phi phi_dot^2) / c_phi
      theta_ddot = ((m/T) s_x + c_phi s_theta (phi_dot^2 + theta_dot^2) + s_phi s_theta phi_ddot
                    + 2 s_phi c_theta phi_dot theta_dot) / (c_phi c_theta)
    """
    return derivatives_with_trig(math.sin(phi), math.cos(phi), math.sin(theta), math.cos(theta),
                                 jerk, snap, thrust_per_mass)


def derivatives_with_trig(sphi, cphi, sth, cth, jerk, snap, thrust_per_mass):
    """:func:`attitude_reference_derivatives` from the angles' sines and cosines."""
    k = 1.0 / thrust_per_mass
    dphi = -k * jerk[1] / cphi
    dtheta = (k * jerk[0] + sphi * sth * dphi) / (cphi * cth)
    ddphi = (-k * snap[1] + sphi * dphi * dphi) / cphi
    ddtheta = (k * snap[0] + cphi * sth * (dphi * dphi + dtheta * dtheta) + sphi * sth * ddphi
               + 2.0 * sphi * cth * dphi * dtheta) / (cphi * cth)
    return dphi, dtheta, ddphi, ddtheta
