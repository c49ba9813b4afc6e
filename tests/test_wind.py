"""Wind models: eq 37 shear, steady wind, 1-cos gusts, the scenarios of docs/paper_corrections.md, Dryden turbulence."""
import math

import numpy as np
import pytest
from scipy import integrate, signal

from sim_bridge.wind import (WIND_MODELS, ConstantWind, DiscreteGusts, DrydenTurbulence, NoWind,
                             PaperShear, SumWind, dryden_parameters, dryden_psd, make_wind)

pytestmark = pytest.mark.physics

P0 = (1.0, -2.0, 8.0)
GUST_DIR = (2.0 / 3.0, 2.0 / 3.0, 1.0 / 3.0)  # (1, 1, 0.5) / 1.5
SIN_27 = 0.45399049973954675                   # sin(0.15 pi)


def close(a, b, tol=1e-12):
    return all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


# --- deterministic models -------------------------------------------------------------------

@pytest.mark.parametrize("t, w", [(0.0, 0.2 * math.sqrt(0.5)), (2.5, 0.2), (5.0, 0.2 * math.sqrt(0.5)),
                                  (7.5, 0.0), (12.5, -0.2), (16.0, -0.2 * SIN_27)])
def test_paper_shear_matches_eq37_hand_worked(t, w):
    assert close(PaperShear().velocity(t, P0), (w, w, w))
    assert close(make_wind("paper", amplitude=1.0).velocity(t, P0), (5 * w, 5 * w, 5 * w))


def test_no_wind_and_constant_wind():
    wind = ConstantWind((3.0, -1.0, 0.5))
    for t in (0.0, 1.234, 100.0):
        assert NoWind().velocity(t, P0) == (0.0, 0.0, 0.0)
        assert wind.velocity(t, (t, -t, 2 * t)) == (3.0, -1.0, 0.5)
    assert make_wind("constant").velocity(7.0, P0) == (5.0, 0.0, 0.0)


def test_gust_shape_direction_and_repetition():
    gust = DiscreteGusts(5.0, (1.0, 1.0, 0.5), duration=2.0, first_start=15.0, period=10.0, count=2)
    assert close(gust.velocity(16.0, P0), tuple(5.0 * d for d in GUST_DIR))  # peak at mid-duration
    assert close(gust.velocity(15.5, P0), tuple(2.5 * d for d in GUST_DIR))  # 1 - cos(pi/2) = 1
    assert close(gust.velocity(26.0, P0), gust.velocity(16.0, P0))           # repeats each period
    assert close(gust.velocity(25.5, P0), gust.velocity(15.5, P0))
    for t in (0.0, 14.9, 15.0, 17.0, 17.5, 24.0, 36.0, 46.0):                # outside, ends, count
        assert close(gust.velocity(t, P0), (0.0, 0.0, 0.0))
    single = DiscreteGusts(4.0, (0.0, 0.0, -2.0), duration=1.0, first_start=2.0)
    assert close(single.velocity(2.5, P0), (0.0, 0.0, -4.0))
    assert single.velocity(12.5, P0) == (0.0, 0.0, 0.0)


def test_gust_scenario_defaults():
    gust = make_wind("gust")
    assert close(gust.velocity(16.0, P0), tuple(5.0 * d for d in GUST_DIR))
    assert close(gust.velocity(96.0, P0), tuple(5.0 * d for d in GUST_DIR))
    assert close(gust.velocity(20.0, P0), (0.0, 0.0, 0.0))


@pytest.mark.parametrize("name, speed", [("strong", 5.0), ("harder", 10.0)])
def test_design_scenarios_are_the_sum_of_their_parts(name, speed):
    wind = make_wind(name)
    gust = DiscreteGusts(speed, (1, 1, 0.5), 2.0, 15.0, 10.0)
    parts = SumWind(ConstantWind((speed, 0.0, 0.0)), gust, PaperShear())
    for t in np.linspace(0.0, 60.0, 601):
        assert close(wind.velocity(t, P0), parts.velocity(t, P0))
    # hand-worked: t = 16 s is mid-gust, eq 37 gives 0.2 sin(1.85 pi) = -0.2 sin(0.15 pi)
    s = -0.2 * SIN_27
    expected = (speed + speed * GUST_DIR[0] + s, speed * GUST_DIR[1] + s, speed * GUST_DIR[2] + s)
    assert close(wind.velocity(16.0, P0), expected, 1e-9)
    assert close(wind.velocity(12.5, P0), (speed - 0.2, -0.2, -0.2), 1e-9)


def test_make_wind_knows_every_listed_name():
    assert set(WIND_MODELS) == {"none", "paper", "constant", "gust", "dryden", "strong", "harder"}
    for name in WIND_MODELS:
        w = make_wind(name, seed=1).velocity(0.5, P0)
        assert len(w) == 3 and all(isinstance(c, float) and math.isfinite(c) for c in w)


# --- bad input -----------------------------------------------------------------------------

@pytest.mark.parametrize("name, options, word", [
    ("gust", {"duration": -1.0}, "duration"),
    ("gust", {"peak": float("nan")}, "peak"),
    ("gust", {"direction": (0, 0, 0)}, "direction"),
    ("gust", {"period": 1.0}, "period"),
    ("gust", {"count": 0}, "count"),
    ("constant", {"vector": (float("nan"), 0, 0)}, "vector"),
    ("paper", {"amplitude": float("inf")}, "amplitude"),
    ("paper", {"speed": 3.0}, "speed"),
    ("dryden", {"intensity": "extreme"}, "intensity"),
    ("dryden", {"airspeed": 0.0}, "airspeed"),
    ("dryden", {"dt": -0.01}, "dt"),
    ("dryden", {"altitude": 500.0}, "altitude"),
])
def test_bad_options_name_the_option(name, options, word):
    with pytest.raises(ValueError, match=word):
        make_wind(name, **options)


def test_unknown_name_lists_allowed():
    with pytest.raises(ValueError, match="tornado") as err:
        make_wind("tornado")
    assert all(name in str(err.value) for name in WIND_MODELS)


# --- Dryden --------------------------------------------------------------------------------

def test_dryden_parameters_hand_worked():
    # h = 100 ft: 0.177 + 0.0823 = 0.2593; L_u = 100 ft / 0.2593^1.2; sigma_w = 3 kt = 1.5433 m/s
    (su, sv, sw), (lu, lv, lw) = dryden_parameters("moderate", 30.48)
    assert sw == pytest.approx(1.54333, rel=1e-4) and lw == pytest.approx(30.48, rel=1e-9)
    assert su == sv == pytest.approx(2.6481, rel=1e-3)
    assert lu == lv == pytest.approx(153.98, rel=1e-3)
    assert dryden_parameters("moderate", 1.0) == dryden_parameters("moderate", 3.048)  # 10 ft clamp
    assert dryden_parameters("severe", 30.48)[0][2] == pytest.approx(1.5 * sw)


@pytest.mark.parametrize("component", "uvw")
def test_dryden_psd_one_sided_integrates_to_sigma_squared(component):
    total, _ = integrate.quad(lambda w: dryden_psd(component, w, 1.7, 40.0, 6.0), 0.0, np.inf)
    assert total == pytest.approx(1.7 ** 2, rel=1e-6)


DT, V, N = 0.01, 20.0, 400_000


@pytest.fixture(scope="module")
def dryden_series():
    wind = DrydenTurbulence("moderate", airspeed=V, altitude=8.0, seed=7, dt=DT)
    return wind, np.array([wind.velocity(k * DT, P0) for k in range(N)])


def test_dryden_std_matches_sigma(dryden_series):
    wind, series = dryden_series
    assert np.abs(series.mean(axis=0)).max() < 0.15 * max(wind.sigma)
    np.testing.assert_allclose(series.std(axis=0), wind.sigma, rtol=0.10)


@pytest.mark.parametrize("axis, component", [(0, "u"), (1, "v"), (2, "w")])
def test_dryden_welch_psd_matches_analytic(dryden_series, axis, component):
    wind, series = dryden_series
    f, p_hz = signal.welch(series[:, axis], fs=1.0 / DT, nperseg=8192)
    omega, phi = 2.0 * np.pi * f, p_hz / (2.0 * np.pi)  # one-sided per Hz -> per rad/s
    analytic = dryden_psd(component, omega, wind.sigma[axis], wind.length[axis], V)
    edges = np.geomspace(0.03, 10.0, 7)  # Hz; stays well below the 50 Hz Nyquist
    for lo, hi in zip(edges[:-1], edges[1:]):
        band = (f >= lo) & (f < hi)
        ratio = phi[band].mean() / analytic[band].mean()
        assert abs(math.log(ratio)) < math.log(1.25), (component, lo, hi, ratio)
    # the spectrum really does fall: a white or mis-scaled L would fail the bands above
    assert analytic[(f > 0.03) & (f < 0.05)].mean() > 20 * analytic[(f > 5) & (f < 10)].mean()


def test_dryden_intensities_scale_with_w20():
    series = {}
    for level in ("light", "moderate", "severe"):
        wind = DrydenTurbulence(level, airspeed=V, altitude=8.0, seed=3, dt=DT)
        series[level] = np.array([wind.velocity(k * DT, P0) for k in range(20_000)])
    np.testing.assert_allclose(series["moderate"], 2.0 * series["light"], atol=1e-12)  # 30/15 kt
    np.testing.assert_allclose(series["severe"], 3.0 * series["light"], atol=1e-12)    # 45/15 kt
    stds = [DrydenTurbulence(level, V, 8.0, seed, DT) for level, seed in
            (("light", 1), ("moderate", 2), ("severe", 3))]
    stds = [np.std([w.velocity(k * DT, P0)[0] for k in range(50_000)]) for w in stds]
    assert stds[0] < stds[1] < stds[2]


def test_dryden_deterministic_with_seed_and_reset():
    def run(wind):
        return [wind.velocity(k * 0.001, P0) for k in range(3000)]
    a = DrydenTurbulence("moderate", 5.0, 8.0, seed=11, dt=0.001)
    first = run(a)
    assert run(DrydenTurbulence("moderate", 5.0, 8.0, seed=11, dt=0.001)) == first
    assert run(DrydenTurbulence("moderate", 5.0, 8.0, seed=12, dt=0.001)) != first
    a.reset()
    assert run(a) == first
    assert run(make_wind("dryden", seed=11)) == first


def test_dryden_zero_order_hold_and_coarse_calls():
    fine = DrydenTurbulence("severe", 10.0, 5.0, seed=2, dt=0.01)
    coarse = DrydenTurbulence("severe", 10.0, 5.0, seed=2, dt=0.01)
    held = [fine.velocity(0.05 + 0.001 * j, P0) for j in range(10)]  # inside one sample
    assert all(v == held[0] for v in held)
    assert fine.velocity(0.06, P0) != held[0]
    fine_series = [fine.velocity(k * 0.01, P0) for k in range(7, 500)]
    assert all(coarse.velocity(k * 0.01, P0) == fine_series[k - 7] for k in range(7, 500, 7))
    with pytest.raises(ValueError, match="reset"):
        coarse.velocity(0.5, P0)


def test_dryden_axes_follow_the_mean_wind():
    still = DrydenTurbulence("moderate", 5.0, 8.0, seed=4, dt=0.01)
    west = DrydenTurbulence("moderate", 5.0, 8.0, seed=4, dt=0.01, mean_wind=(0.0, 3.0, 0.0))
    for k in range(0, 2000, 13):
        u, v, w = still.velocity(k * 0.01, P0)  # no mean wind: u = +x, v = +y, w = +z
        assert close(west.velocity(k * 0.01, P0), (-v, 3.0 + u, w), 1e-12)  # u = +y, v = -x


@pytest.mark.parametrize("direction, speed, expected", [(180.0, 5.0, (5.0, 0.0, 0.0)), (270.0, 3.0, (0.0, -3.0, 0.0)),
                                                        (0.0, 2.0, (-2.0, 0.0, 0.0)), (90.0, 4.0, (0.0, 4.0, 0.0))])
def test_sim_wind_speed_and_direction_set_the_constant_wind_over_the_command_line_too(direction, speed, expected):
    """SIM_WIND_SPD / SIM_WIND_DIR (from where, clockwise from north) give the constant wind's
    vector in NWU: from the west (270) it blows east, -y; the defaults are the built-in 5 m/s north."""
    from sim_bridge.param_decls import default_sim_params
    from sim_bridge.simulation import Simulation
    p = default_sim_params()
    p.update({"SIM_WIND": WIND_MODELS.index("constant"), "SIM_WIND_SPD": speed, "SIM_WIND_DIR": direction})
    sim = Simulation(p.as_dict())
    assert tuple(sim.wind.velocity(0.0, (0.0, 0.0, 1.0))) == pytest.approx(expected, abs=1e-12)
    gust = default_sim_params()
    gust.update({"SIM_WIND": WIND_MODELS.index("gust"), "SIM_WIND_SPD": speed})
    assert Simulation(gust.as_dict()).wind.peak == speed
