"""Flight logs: a MAVLink telemetry log (.tlog, one per link, what pymavlink's mavlogdump.py
reads) and the controller's internal signals as CSV, one row per control step."""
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

    def close(self) -> None:
        self._csv_file.flush()
        self._csv_file.close()
        for link in self.links.values():
            if link is not None:
                link.close_tlog()
