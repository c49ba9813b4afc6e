"""Campaign wind: the sample's wind inputs as options of its wind model (sim_bridge.wind.make_wind)."""
from __future__ import annotations

import math

WIND_INPUTS = ("wind_speed", "wind_toward_deg", "wind_elevation_deg", "gust_start_s",
               "gust_period_s", "gust_length_s", "turbulence", "turbulence_altitude_m")
DRYDEN_MIN_AIRSPEED_MPS = 1.0  # Dryden's V = max(wind_speed, this): the air passing a hovering vehicle


def _direction(inputs: dict) -> tuple[float, float, float]:
    az = math.radians(float(inputs.get("wind_toward_deg", 0.0)))
    el = math.radians(float(inputs.get("wind_elevation_deg", 0.0)))
    return (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))


def wind_options(model: str, inputs: dict) -> dict:
    """make_wind options of ``model`` from the sample's wind inputs (inputs a model does not use
    are ignored; a model's own defaults fill what the spec does not give)."""
    options: dict = {}
    speed = inputs.get("wind_speed")
    has_direction = "wind_toward_deg" in inputs or "wind_elevation_deg" in inputs
    d = _direction(inputs)
    if model == "constant":
        if speed is not None or has_direction:
            s = 5.0 if speed is None else float(speed)
            options["vector"] = tuple(s * c for c in d)
    elif model == "dryden":
        if speed is not None or has_direction:
            s = 0.0 if speed is None else float(speed)
            options["mean_wind"] = tuple(s * c for c in d)
            options["airspeed"] = max(s, DRYDEN_MIN_AIRSPEED_MPS)
        if "turbulence" in inputs:
            options["intensity"] = inputs["turbulence"]
        if "turbulence_altitude_m" in inputs:
            options["altitude"] = float(inputs["turbulence_altitude_m"])
    elif model == "gust":
        if speed is not None:
            options["peak"] = float(speed)
        if has_direction:
            options["direction"] = d
        for name, option in (("gust_start_s", "first_start"), ("gust_period_s", "period"),
                             ("gust_length_s", "duration")):
            if name in inputs:
                options[option] = float(inputs[name])
    elif model == "paper":
        if speed is not None:
            options["amplitude"] = float(speed)
    return options
