"""Wind models of the simulator: the air's velocity over ground in the paper's inertial frame.

Frame and units: North-West-Up (x north, y west, z up), metres, seconds, m/s.  Every model has
``velocity(t, position) -> (W_x, W_y, W_z)`` (the paper's W of the relative-velocity equation,
t in s, position in m) and ``reset()``, which restores the initial state (a seeded model then
repeats its sequence).  ``velocity`` is called once per physics step with t non-decreasing, so it
is plain ``math`` on floats; stochastic models precompute their discrete filters at construction.

Scenarios (:func:`make_wind`, names in :data:`WIND_MODELS`): ``none``, ``paper`` (eq 37),
``constant``, ``gust``, ``dryden``, and ``strong`` / ``harder`` exactly as docs/paper_corrections.md
defines ``strong_wind`` / ``harder_wind``.
"""
from __future__ import annotations

import math
from typing import Protocol

import numpy as np

Vec3 = tuple[float, float, float]

FOOT_M = 0.3048                  # m per ft (MIL-F-8785C is written in feet and knots)
KNOT_MPS = 1852.0 / 3600.0       # m/s per knot
W20_KNOTS = {"light": 15.0, "moderate": 30.0, "severe": 45.0}  # wind speed at 20 ft
DRYDEN_MIN_ALTITUDE_FT = 10.0    # clamp, as Simulink's Dryden block does
DRYDEN_MAX_ALTITUDE_FT = 1000.0  # top of the low-altitude model
_CHUNK_STEPS = 4096              # turbulence noise drawn this many steps at a time


class WindModel(Protocol):
    def velocity(self, t: float, position: Vec3) -> Vec3: ...
    def reset(self) -> None: ...


def _finite(name: str, value) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return x


def _positive(name: str, value) -> float:
    x = _finite(name, value)
    if x <= 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return x


def _vec3(name: str, value) -> Vec3:
    try:
        items = list(value)
    except TypeError:
        raise ValueError(f"{name} must be 3 numbers, got {value!r}") from None
    if len(items) != 3:
        raise ValueError(f"{name} must be 3 numbers, got {value!r}")
    return tuple(_finite(name, v) for v in items)


class NoWind:
    """Still air: W = 0."""

    def velocity(self, t: float, position: Vec3) -> Vec3:
        return (0.0, 0.0, 0.0)

    def reset(self) -> None:
        pass


class ConstantWind:
    """Steady wind ``vector`` (m/s, NWU) everywhere and always."""

    def __init__(self, vector: Vec3 = (5.0, 0.0, 0.0)):
        self.vector = _vec3("vector", vector)

    def velocity(self, t: float, position: Vec3) -> Vec3:
        return self.vector

    def reset(self) -> None:
        pass


class PaperShear:
    """The paper's wind shear, eq 37: W_x = W_y = W_z = amplitude sin(pi t / 10 + pi / 4), m/s."""

    def __init__(self, amplitude: float = 0.2):
        self.amplitude = _finite("amplitude", amplitude)

    def velocity(self, t: float, position: Vec3) -> Vec3:
        w = self.amplitude * math.sin(math.pi * t / 10.0 + math.pi / 4.0)  # eq 37
        return (w, w, w)

    def reset(self) -> None:
        pass


class DiscreteGusts:
    """1-cos discrete gusts (MIL-F-8785C / MIL-HDBK-1797), repeated.

    Inside a gust the wind is ``peak/2 (1 - cos(2 pi tau / duration))`` m/s along the normalised
    ``direction`` (NWU), tau in [0, duration] s since the gust began: zero at both ends, ``peak``
    at mid-duration.  Gusts begin at ``first_start`` s and then every ``period`` s (None: a single
    gust); ``count`` (None: unlimited) caps how many.  Outside gusts the wind is zero.
    """

    def __init__(self, peak: float, direction: Vec3, duration: float, first_start: float,
                 period: float | None = None, count: int | None = None):
        self.peak = _finite("peak", peak)
        if self.peak < 0.0:
            raise ValueError(f"peak must be >= 0 (reverse direction instead), got {peak!r}")
        dx, dy, dz = _vec3("direction", direction)
        norm = math.sqrt(dx * dx + dy * dy + dz * dz)
        if norm == 0.0:
            raise ValueError("direction must be a non-zero vector")
        self.direction = (dx / norm, dy / norm, dz / norm)
        self.duration = _positive("duration", duration)
        self.first_start = _finite("first_start", first_start)
        self.period = None if period is None else _positive("period", period)
        if self.period is not None and self.period < self.duration:
            raise ValueError(f"period ({period!r}) must be >= duration ({duration!r})")
        if count is not None and not (isinstance(count, (int, np.integer))
                                      and not isinstance(count, bool) and count >= 1):
            raise ValueError(f"count must be a positive integer or None, got {count!r}")
        self.count = 1 if self.period is None else (None if count is None else int(count))

    def speed(self, t: float) -> float:
        """Gust speed (m/s) along ``direction`` at time t (s)."""
        since = t - self.first_start
        if since < 0.0:
            return 0.0
        index = 0 if self.period is None else math.floor(since / self.period)
        if self.count is not None and index >= self.count:
            return 0.0
        tau = since - index * self.period if index else since
        if tau > self.duration:
            return 0.0
        return 0.5 * self.peak * (1.0 - math.cos(2.0 * math.pi * tau / self.duration))

    def velocity(self, t: float, position: Vec3) -> Vec3:
        s = self.speed(t)
        return (s * self.direction[0], s * self.direction[1], s * self.direction[2])

    def reset(self) -> None:
        pass


def dryden_parameters(intensity: str, altitude: float) -> tuple[Vec3, Vec3]:
    """MIL-F-8785C low-altitude Dryden scales: ((sigma_u, sigma_v, sigma_w) m/s, (L_u, L_v, L_w) m).

    h = altitude in ft, clamped below at 10 ft: L_w = h, L_u = L_v = h / (0.177 + 0.000823 h)^1.2,
    sigma_w = 0.1 W20, sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4, with W20 = 15 / 30 /
    45 kt for light / moderate / severe.  (MIL-HDBK-1797 writes the same with 2 L_v = L_u, 2 L_w = h.)
    """
    if intensity not in W20_KNOTS:
        raise ValueError(f"intensity must be one of {sorted(W20_KNOTS)}, got {intensity!r}")
    h_ft = max(_finite("altitude", altitude) / FOOT_M, DRYDEN_MIN_ALTITUDE_FT)
    if h_ft > DRYDEN_MAX_ALTITUDE_FT:
        raise ValueError(f"altitude must be below {DRYDEN_MAX_ALTITUDE_FT * FOOT_M:.1f} m "
                         f"(low-altitude Dryden model), got {altitude!r}")
    k = 0.177 + 0.000823 * h_ft
    length_u = h_ft / k ** 1.2 * FOOT_M
    sigma_w = 0.1 * W20_KNOTS[intensity] * KNOT_MPS
    sigma_u = sigma_w / k ** 0.4
    return (sigma_u, sigma_u, sigma_w), (length_u, length_u, h_ft * FOOT_M)


def dryden_psd(component: str, omega, sigma: float, L: float, V: float):
    """Analytic Dryden PSD Phi(omega), (m/s)^2/(rad/s), ONE-SIDED: integral over omega in [0, inf) = sigma^2.

    u: sigma^2 (2L / (pi V)) / (1 + (L omega / V)^2);
    v, w: sigma^2 (L / (pi V)) (1 + 3 (L omega / V)^2) / (1 + (L omega / V)^2)^2.
    It equals |H(j omega)|^2 of the forming filter driven by unit white noise (one-sided PSD 1).
    Compare with ``scipy.signal.welch`` (one-sided, per Hz) as Phi = P_welch / (2 pi).
    """
    x = (L * np.asarray(omega, dtype=float) / V) ** 2
    if component == "u":
        return sigma * sigma * (2.0 * L / (math.pi * V)) / (1.0 + x)
    if component in ("v", "w"):
        return sigma * sigma * (L / (math.pi * V)) * (1.0 + 3.0 * x) / (1.0 + x) ** 2
    raise ValueError(f"component must be 'u', 'v' or 'w', got {component!r}")


def dryden_filter(component: str, sigma: float, L: float, V: float) -> tuple[list, list]:
    """Forming filter H(s) as (numerator, denominator) in descending powers of s; T = L / V.

    H_u = sigma sqrt(2 L/(pi V)) / (1 + T s);  H_v, H_w = sigma sqrt(L/(pi V)) (1 + sqrt3 T s) / (1 + T s)^2.
    """
    T = L / V
    if component == "u":
        return [sigma * math.sqrt(2.0 * T / math.pi)], [T, 1.0]
    gain = sigma * math.sqrt(T / math.pi)
    return [gain * math.sqrt(3.0) * T, gain], [T * T, 2.0 * T, 1.0]


def _sampled_filter(num: list, den: list, dt: float):
    """Exact sampling at dt of H(s) driven by unit (one-sided PSD 1, i.e. intensity pi) white noise.

    Returns (A_d, S, C, S0): x[k+1] = A_d x[k] + S n[k], y = C x, n ~ N(0, I); S0 draws the
    stationary initial state (x0 = S0 n).  Van Loan's method gives the noise covariance Q_d.
    """
    from scipy import linalg, signal  # lazily: a 1 s import nobody else at start-up needs
    A, B, C, D = signal.tf2ss(num, den)
    if np.any(D != 0.0):
        raise ValueError("Dryden forming filter must be strictly proper")
    n = A.shape[0]
    noise = math.pi * (B @ B.T)  # two-sided intensity pi = one-sided PSD 1
    van_loan = linalg.expm(np.block([[-A, noise], [np.zeros((n, n)), A.T]]) * dt)
    A_d = van_loan[n:, n:].T
    Q_d = A_d @ van_loan[:n, n:]
    P = linalg.solve_continuous_lyapunov(A, -noise)  # stationary covariance

    def sqrtm_psd(M):
        vals, vecs = linalg.eigh(0.5 * (M + M.T))
        return vecs * np.sqrt(np.clip(vals, 0.0, None))

    return A_d, sqrtm_psd(Q_d), C.ravel(), sqrtm_psd(P)


def _step2(c: tuple, x: tuple, n1: float, n2: float) -> tuple[float, float]:
    """One step of a 2-state sampled filter, c = (A_d row-major, S row-major, C)."""
    x0, x1 = x
    return (c[0] * x0 + c[1] * x1 + c[4] * n1 + c[5] * n2,
            c[2] * x0 + c[3] * x1 + c[6] * n1 + c[7] * n2)


class DrydenTurbulence:
    """Dryden turbulence (MIL-F-8785C low altitude) on top of a steady ``mean_wind``, m/s NWU.

    ``intensity`` 'light' | 'moderate' | 'severe'; ``airspeed`` V (m/s) is the fixed reference
    speed at which the frozen field passes the vehicle (sets the time scales L/V); ``altitude``
    (m, above ground) is the fixed reference height of the scales (the vehicle's own height is not
    followed); ``dt`` (s) the turbulence sample time.  Samples are taken at t = k dt and held
    (zero-order hold); a call at a later t advances as many steps as t has moved.  The filters start
    in their stationary state, so the series is stationary from t = 0.

    Directions: u (longitudinal) along the horizontal direction of ``mean_wind``, v (lateral) 90 deg
    counter-clockwise from it seen from above (z x u), w along +z.  With no horizontal mean wind,
    u is along +x (north), v along +y (west), w along +z (up).
    """

    def __init__(self, intensity: str = "moderate", airspeed: float = 5.0, altitude: float = 8.0,
                 seed: int = 0, dt: float = 0.001, mean_wind: Vec3 = (0.0, 0.0, 0.0)):
        self.airspeed = _positive("airspeed", airspeed)
        self.dt = _positive("dt", dt)
        self.mean_wind = _vec3("mean_wind", mean_wind)
        self.sigma, self.length = dryden_parameters(intensity, altitude)
        self.intensity = intensity
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.seed = int(seed)
        mx, my = self.mean_wind[0], self.mean_wind[1]
        horizontal = math.hypot(mx, my)
        self._u_dir = (mx / horizontal, my / horizontal) if horizontal > 0.0 else (1.0, 0.0)
        filters = [_sampled_filter(*dryden_filter(c, s, L, self.airspeed), self.dt)
                   for c, s, L in zip("uvw", self.sigma, self.length)]
        (au, su, cu, pu), (av, sv, cv, pv), (aw, sw, cw, pw) = filters
        # Coefficients as Python floats for the per-step scalar update.
        self._u = (float(au[0, 0]), float(su[0, 0]), float(cu[0]), float(pu[0, 0]))
        self._v = tuple(float(x) for x in (*av.ravel(), *sv.ravel(), *cv))
        self._w = tuple(float(x) for x in (*aw.ravel(), *sw.ravel(), *cw))
        self._v0, self._w0 = pv, pw
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        start = self._rng.standard_normal(5)
        self._xu = self._u[3] * float(start[0])
        self._xv = tuple(float(x) for x in self._v0 @ start[1:3])
        self._xw = tuple(float(x) for x in self._w0 @ start[3:5])
        self._noise: list = []
        self._next = 0
        self._step = 0
        self._output = self._compose()

    def turbulence(self) -> Vec3:
        """The held (u, v, w) turbulence components (m/s) of the current sample."""
        xv, xw = self._xv, self._xw
        return (self._u[2] * self._xu,
                self._v[8] * xv[0] + self._v[9] * xv[1],
                self._w[8] * xw[0] + self._w[9] * xw[1])

    def _compose(self) -> Vec3:
        u, v, w = self.turbulence()
        cx, cy = self._u_dir
        m = self.mean_wind
        return (m[0] + u * cx - v * cy, m[1] + u * cy + v * cx, m[2] + w)

    def _advance(self) -> None:
        if self._next >= len(self._noise):
            self._noise = self._rng.standard_normal((_CHUNK_STEPS, 5)).tolist()
            self._next = 0
        n0, n1, n2, n3, n4 = self._noise[self._next]
        self._next += 1
        self._xu = self._u[0] * self._xu + self._u[1] * n0
        self._xv = _step2(self._v, self._xv, n1, n2)
        self._xw = _step2(self._w, self._xw, n3, n4)

    def velocity(self, t: float, position: Vec3) -> Vec3:
        step = math.floor(t / self.dt + 1e-6)
        if step != self._step:
            if step < self._step:
                raise ValueError(f"t = {t!r} s is before the held sample (t must be >= 0 and "
                                 "non-decreasing); call reset() to start again")
            for _ in range(step - self._step):
                self._advance()
            self._step = step
            self._output = self._compose()
        return self._output


class SumWind:
    """The sum of several wind models' velocities."""

    def __init__(self, *models: WindModel):
        self.models = models

    def velocity(self, t: float, position: Vec3) -> Vec3:
        wx = wy = wz = 0.0
        for model in self.models:
            x, y, z = model.velocity(t, position)
            wx += x
            wy += y
            wz += z
        return (wx, wy, wz)

    def reset(self) -> None:
        for model in self.models:
            model.reset()


STRONG_GUST_DIRECTION = (1.0, 1.0, 0.5)  # docs/paper_corrections.md, normalised by DiscreteGusts


def _design_wind(speed: float) -> SumWind:
    """docs/paper_corrections.md strong_wind (speed 5) / harder_wind (10): steady + gusts + eq 37 shear."""
    return SumWind(ConstantWind((speed, 0.0, 0.0)),
                   DiscreteGusts(speed, STRONG_GUST_DIRECTION, 2.0, 15.0, 10.0),
                   PaperShear())


# Scenario name -> (factory(seed, **options), default options).
_SCENARIOS = {
    "none": (lambda seed: NoWind(), {}),
    "paper": (lambda seed, **o: PaperShear(**o), {"amplitude": 0.2}),
    "constant": (lambda seed, **o: ConstantWind(**o), {"vector": (5.0, 0.0, 0.0)}),
    "gust": (lambda seed, **o: DiscreteGusts(**o),
             {"peak": 5.0, "direction": STRONG_GUST_DIRECTION, "duration": 2.0,
              "first_start": 15.0, "period": 10.0, "count": None}),
    # Defaults: moderate, V = 5 m/s, the paper's start height z0 = 8 m, sampled at the 1 kHz step.
    "dryden": (lambda seed, **o: DrydenTurbulence(seed=seed, **o),
               {"intensity": "moderate", "airspeed": 5.0, "altitude": 8.0, "dt": 0.001,
                "mean_wind": (0.0, 0.0, 0.0)}),
    "strong": (lambda seed: _design_wind(5.0), {}),
    "harder": (lambda seed: _design_wind(10.0), {}),
}
WIND_MODELS = tuple(_SCENARIOS)  # order = SIM_WIND parameter codes: append, never reorder


def make_wind(name: str, seed: int = 0, **options) -> WindModel:
    """Build the wind scenario ``name`` (one of :data:`WIND_MODELS`); ``options`` override defaults."""
    if name not in _SCENARIOS:
        raise ValueError(f"unknown wind model {name!r}; allowed: {', '.join(WIND_MODELS)}")
    factory, defaults = _SCENARIOS[name]
    unknown = sorted(set(options) - set(defaults))
    if unknown:
        raise ValueError(f"unknown option(s) {', '.join(unknown)} for wind {name!r}; "
                         f"allowed: {', '.join(defaults) or 'none'}")
    return factory(seed, **{**defaults, **options})
