"""Flight logs: a MAVLink telemetry log (.tlog, one per link, what pymavlink's mavlogdump.py
reads), the controller's internal signals as CSV, one row per control step, and the events log
(events.txt: mode transitions, failsafes, alarms, parameter changes), appended line by line.

:meth:`FlightLog.close` flushes and closes everything; the flight loop ends its last step before
the program calls it (a signal only sets a flag), so the CSV holds every step and the tlog ends
on a whole frame."""
from __future__ import annotations

import csv
from pathlib import Path

CSV_COLUMNS = (
    ["t", "time_usec", "x", "y", "z", "x_ref", "y_ref", "z_ref"]
    + [f"{name}_{c}" for name in ("xi", "xi_des", "xi_hat", "s", "s_d", "delta_hat", "d_hat")
       for c in ("z", "phi", "theta", "psi")]
    + ["w_norm", "t1", "t2", "t3", "t4", "u1", "u2", "u3", "u4", "saturated", "latency_us"])


class FlightLog:
    def __init__(self, directory, links: dict):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.links = links
        for name, link in links.items():
            if link is not None:
                link.open_tlog(self.directory / f"{name}.tlog")
        self._csv_file = open(self.directory / "controller.csv", "w", newline="", buffering=1 << 16)
        self._csv = csv.writer(self._csv_file)
        self._csv.writerow(CSV_COLUMNS)

    def write_step(self, t, sample, out, controller, commands, latency_us) -> None:
        st = controller.inner.status
        p = sample.measurement.position
        xi_hat = [a + b for a, b in zip(out.xi, st.observer_error)]
        self._csv.writerow([
            f"{t:.6f}", sample.time_usec, *p, *out.reference.position, *out.xi,
            *out.attitude_reference.xi, *xi_hat, *st.filtered_error, *st.filtered_observer_error,
            *st.nn_estimate, *st.disturbance_estimate, controller.inner.weight_norm(),
            *out.thrusts, *commands, int(out.saturated), f"{latency_us:.1f}"])

    def note(self, text: str) -> None:
        with open(self.directory / "events.txt", "a") as f:
            f.write(text + "\n")

    def event(self, t: float, text: str) -> None:
        """One event at loop time ``t`` (s).  Written as '<t> s  <text>', never 't=' (which marks
        the parameter-change notes that tools read back)."""
        self.note(f"{t:12.6f} s  " + text.replace("t=", "t :"))

    def close(self) -> None:
        self._csv_file.flush()
        self._csv_file.close()
        for link in self.links.values():
            if link is not None:
                link.close_tlog()
