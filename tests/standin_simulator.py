"""A small PX4-protocol simulator of our own, unlike sim_bridge in every way a simulator may be:
a TCP server (PX4's arrangement), system id 255 (pymavlink's default), a home far from Zurich,
a vehicle standing on legs (its body origin ``--legs`` m above the ground at rest), Gazebo's iris
motor model, HIL_SENSOR and HIL_GPS only (no ODOMETRY, no HIL_STATE_QUATERNION), in Gazebo's
order (HIL_SENSOR, then HIL_GPS when a fix is due), no HEARTBEAT before the first command, and
freewheeling (samples in real time, motors off) until that first command; then lockstep.

The physics and the sensor models are sim_bridge's (the plant, the raw sensors: what is under
test is flightctl, not them); the protocol loop is this file's.  It runs ``--seconds`` of
simulated time after the first command, then closes the link and prints a JSON line: the true
position RMSE against flightctl's POSITION_TARGET_LOCAL_NED over the steps after ``--score-after``
s (the take-off done), in flightctl's frame (the origin where the vehicle rested, as flightctl's
first GPS fix puts it), the peak height above the rest and the steps flown.

Faults for the tests of what flightctl does with a simulator that misbehaves (``--fault`` from
``--fault-at`` s after the first command, for ``--fault-for`` s): ``nan_accel`` (HIL_SENSOR's
accelerometer NaN), ``gyro_spike`` (its x gyro at 100 rad/s, beyond any gyro's range),
``clock_back`` (the clock starts again from zero, as a restarted simulator's, the vehicle flying
on), ``no_gps`` (no HIL_GPS).  ``--t0-us`` offsets every time_usec (a clock of Unix time, say); ``--home`` moves the world.
The JSON line also counts the samples answered with every rotor at zero while armed in the air
(``zero_in_air``: the motors cut in flight).

  python tests/standin_simulator.py --port 4561 --seconds 40
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")

from flightctl.frames import Home, vec_flu_to_frd, vec_nwu_to_ned  # noqa: E402
from flightctl.frames import quat_nwu_to_ned, rates_flu_to_frd  # noqa: E402
from flightctl.link import LinkClosedError, MavLink  # noqa: E402
from sim_bridge.param_decls import default_sim_params, sensor_preset_params  # noqa: E402
from sim_bridge.raw_sensors import RawSensors, raw_spec_from_params  # noqa: E402
from sim_bridge.sim_messages import decode_controls, hil_gps_msg, hil_sensor_raw_msg, is_armed  # noqa: E402
from sim_bridge.simulation import Simulation, initial_state  # noqa: E402
from flightctl.trajectory import Hover  # noqa: E402

SYSID, COMPID = 255, 1
HOME = Home(-33.8568, 151.2153, 21.0)  # Sydney: far from PX4's Zurich
RATE_HZ, PHYSICS_PER_SAMPLE = 250, 4


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--score-after", type=float, default=25.0)
    ap.add_argument("--legs", type=float, default=0.055)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--t0-us", type=int, default=0)
    ap.add_argument("--home", default=None, help="LAT,LON,ALT (default Sydney)")
    ap.add_argument("--fault", choices=("nan_accel", "gyro_spike", "clock_back", "no_gps"), default=None)
    ap.add_argument("--fault-at", type=float, default=15.0)
    ap.add_argument("--fault-for", type=float, default=0.1)
    args = ap.parse_args(argv)
    home = HOME if args.home is None else Home(*(float(v) for v in args.home.split(",")))
    p = default_sim_params()
    p.load(os.path.join(os.path.dirname(__file__), "..", "params", "sim_iris.params"))
    p.update(sensor_preset_params("raw"))
    p.update({"SIM_SEED": args.seed, "SIM_WIND": 0})
    values = p.as_dict()
    sim = Simulation(values, initial_state("ground", Hover((0.0, 0.0, 0.0), 1.0).sample(0.0)))
    period_us = 1e6 / RATE_HZ
    raw = RawSensors(raw_spec_from_params(values), 1.0 / RATE_HZ, args.seed, home.alt_m, float(values["SIM_MAG_STR"]),
                     float(values["SIM_MAG_INC"]), float(values["SIM_MAG_DEC"]))
    link = MavLink.tcp_server(args.port, source_system=SYSID, source_component=COMPID)
    mav = link.mav
    legs = (0.0, 0.0, args.legs)

    def world_ned():  # the body origin, on its legs, in NED about the home
        pos = sim.plant.position
        return vec_nwu_to_ned((pos[0] + legs[0], pos[1] + legs[1], pos[2] + legs[2]))

    clock = {"t0_us": args.t0_us}  # the simulator's clock: time_usec = t0 + k period

    def in_fault(k: int) -> bool:
        if commanded is None or args.fault is None:
            return False
        t = (k - commanded) / RATE_HZ
        return args.fault_at <= t < args.fault_at + args.fault_for

    def sample_us(k: int) -> int:
        return clock["t0_us"] + int(round(k * period_us))

    def sample(k: int) -> list:
        """Gazebo's order: HIL_SENSOR, then HIL_GPS when a (delayed) fix is due."""
        if args.fault == "clock_back" and in_fault(k) and clock["t0_us"] == args.t0_us:
            clock["t0_us"] = args.t0_us - int(round(k * period_us))  # restarts at zero
        t_us = sample_us(k)
        t_phys = int(round(k * period_us))  # the sensors' own models run on the physics' time
        plant = sim.plant
        position_ned, velocity_ned = world_ned(), vec_nwu_to_ned(plant.velocity)
        q_ned = quat_nwu_to_ned(plant.quaternion)
        specific_force = plant.specific_force_body(sim.wind_now)
        accel, gyro, mag, baro, fields = raw.sample(t_phys, vec_flu_to_frd(specific_force),
                                                    rates_flu_to_frd(plant.rates), q_ned, home.alt_m - position_ned[2])
        if in_fault(k) and args.fault == "nan_accel":
            accel = (math.nan, accel[1], accel[2])
        elif in_fault(k) and args.fault == "gyro_spike":
            gyro = (100.0, gyro[1], gyro[2])
        msgs = [hil_sensor_raw_msg(mav, t_us, accel, gyro, mag, baro, fields)]
        raw.gps_measure(t_phys, position_ned, velocity_ned)
        for fix in raw.gps_due(t_phys):
            if in_fault(k) and args.fault == "no_gps":
                continue  # the receiver is gone
            msgs.append(hil_gps_msg(mav, 1_700_000_000_000_000 + fix.time_us, fix.position_ned, fix.velocity_ned,
                                    home, max(1, int(round(100 * fix.eph_m))), max(1, int(round(100 * fix.epv_m)))))
        return msgs

    rest = world_ned()  # flightctl's origin is its first fix: where the vehicle rests
    k, commanded, target = 1, None, None
    sum_sq = scored = zero_in_air = 0
    peak = 0.0
    deadline = None
    try:
        while link.peer is None:  # a TCP server: wait for the autopilot to connect
            link.poll(0.05)
        next_wall = time.monotonic()
        while True:
            link.send_batch(sample(k))
            got = None
            wait_until = time.monotonic() + (1.0 if commanded else period_us * 1e-6)
            while got is None and time.monotonic() < wait_until:
                for msg, _ in link.poll(0.002):
                    kind = msg.get_type()
                    if kind == "POSITION_TARGET_LOCAL_NED":
                        target = (msg.x, msg.y, msg.z)
                    elif kind == "HIL_ACTUATOR_CONTROLS" and msg.time_usec >= sample_us(k):
                        got = msg
            if got is None and commanded is None:  # freewheeling: real time, motors off
                next_wall += period_us * 1e-6
                time.sleep(max(next_wall - time.monotonic(), 0.0))
                rotors, armed = [0.0] * 4, False
            elif got is None:
                break  # the autopilot stopped answering
            else:
                if commanded is None:
                    commanded = k
                    deadline = k + int(args.seconds * RATE_HZ)
                rotors, _, _ = decode_controls(got)
                armed = is_armed(got)
                if armed and max(rotors) <= 0.0 and rest[2] - world_ned()[2] > 0.2:
                    zero_in_air += 1
            for _ in range(PHYSICS_PER_SAMPLE):
                sim.step(rotors, armed) if commanded else sim.freewheel_step()
            here = world_ned()
            height = rest[2] - here[2]
            peak = max(peak, height)
            if commanded and target is not None and (k - commanded) / RATE_HZ >= args.score_after:
                true_local = (here[0] - rest[0], here[1] - rest[1], here[2] - rest[2])
                sum_sq += sum((a - b) ** 2 for a, b in zip(true_local, target))
                scored += 1
            k += 1
            if deadline is not None and k >= deadline:
                break
    except (LinkClosedError, KeyboardInterrupt):
        pass
    finally:
        link.close()
    print(json.dumps({"rmse_position": math.sqrt(sum_sq / scored) if scored else None, "scored_steps": scored,
                      "peak_height_m": peak, "commanded_from_sample": commanded, "samples": k,
                      "zero_in_air": zero_in_air, "home": [home.lat_deg, home.lon_deg, home.alt_m]}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
