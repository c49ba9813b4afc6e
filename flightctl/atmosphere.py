"""The atmosphere and the Earth's magnetic field: what a barometer and a magnetometer read.

The vehicle emulator makes its barometer and magnetometer readings with these models, and the
flight controller's estimator reads them back with the same ones (pressure to height, field to
heading).  Pure math on floats.
"""
from __future__ import annotations

import math

from flightctl.rotations import Quat, Vec3, rotate_inverse

# --------------------------------------------------------------------------------------------
# Barometer: the International Standard Atmosphere's troposphere (valid below 11 km).
# --------------------------------------------------------------------------------------------

ISA_SEA_LEVEL_PRESSURE_HPA = 1013.25
ISA_SEA_LEVEL_TEMPERATURE_K = 288.15
ISA_LAPSE_RATE_K_PER_M = 0.0065
_ISA_EXPONENT = 5.25588  # g0 M / (R L): the ISA's defining constant, not our gravity
_KELVIN_OFFSET = 273.15


def isa_pressure_hpa(alt_amsl_m: float) -> float:
    """Static pressure (hPa, HIL_SENSOR abs_pressure) at an altitude above mean sea level (m)."""
    ratio = 1.0 - ISA_LAPSE_RATE_K_PER_M * alt_amsl_m / ISA_SEA_LEVEL_TEMPERATURE_K
    return ISA_SEA_LEVEL_PRESSURE_HPA * ratio ** _ISA_EXPONENT


def isa_pressure_altitude_m(pressure_hpa: float) -> float:
    """Pressure altitude (m, HIL_SENSOR pressure_alt) of a static pressure: inverse of the above."""
    ratio = (pressure_hpa / ISA_SEA_LEVEL_PRESSURE_HPA) ** (1.0 / _ISA_EXPONENT)
    return (1.0 - ratio) * ISA_SEA_LEVEL_TEMPERATURE_K / ISA_LAPSE_RATE_K_PER_M


def isa_temperature_degc(alt_amsl_m: float) -> float:
    """Air temperature (degC, HIL_SENSOR temperature) at an altitude AMSL."""
    return ISA_SEA_LEVEL_TEMPERATURE_K - ISA_LAPSE_RATE_K_PER_M * alt_amsl_m - _KELVIN_OFFSET


# --------------------------------------------------------------------------------------------
# Magnetometer: a fixed earth field, seen in body FRD.
# --------------------------------------------------------------------------------------------


def earth_field_ned_gauss(intensity_gauss: float, inclination_deg: float, declination_deg: float) -> Vec3:
    """Earth's field in NED (gauss) from total intensity, inclination (positive down) and
    declination (positive east of true north)."""
    inc, dec = math.radians(inclination_deg), math.radians(declination_deg)
    horizontal = intensity_gauss * math.cos(inc)
    return (horizontal * math.cos(dec), horizontal * math.sin(dec), intensity_gauss * math.sin(inc))


# Approximate WMM field at PX4_SITL_HOME (0.48 G, inclination 63.6 deg, declination 3.2 deg E).
# It does not follow a changed Home: pass the field for another place explicitly.
EARTH_FIELD_NED_GAUSS = earth_field_ned_gauss(0.48, 63.6, 3.2)


def mag_body_frd_gauss(q_body_to_ned: Quat, field_ned_gauss: Vec3 = EARTH_FIELD_NED_GAUSS) -> Vec3:
    """What a magnetometer reads in body FRD axes (gauss, HIL_SENSOR xmag..zmag): R^T B_ned."""
    return rotate_inverse(q_body_to_ned, field_ned_gauss)
