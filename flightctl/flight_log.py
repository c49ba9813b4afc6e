"""Flight logs: a MAVLink telemetry log (.tlog, one per link, what pymavlink's mavlogdump.py
reads), the controller's internal signals as CSV, one row per control step, and the events log
(events.txt: mode transitions, failsafes, alarms, parameter changes), appended line by line.

:meth:`FlightLog.close` flushes and closes everything; the flight loop ends its last step before
the program calls it (a signal only sets a flag), so the CSV holds every step and the tlog ends
on a whole frame."""
from __future__ import annotations

import csv
from pathlib import Path

INNER_SIGNALS = ("xi_hat", "s", "s_d", "delta_hat", "d_hat")
TRN_SIGNALS = ("trn_e_d", "trn_s", "trn_s_d", "trn_delta_hat", "trn_d_hat")  # the translational NN + DO
CSV_COLUMNS = (
    ["t", "time_usec", "x", "y", "z", "x_ref", "y_ref", "z_ref"]
    + [f"{name}_{c}" for name in ("xi", "xi_des") + INNER_SIGNALS for c in ("z", "phi", "theta", "psi")]
    + ["w_norm"]
    + [f"{name}_{a}" for name in TRN_SIGNALS for a in ("x", "y")]
    + ["trn_w_norm", "t1", "t2", "t3", "t4", "u1", "u2", "u3", "u4", "saturated", "latency_us", "mode"]
    + ["est_err_h", "est_err_v", "est_err_tilt_deg", "est_err_heading_deg"])  # against the truth, when sent
NAN4, NAN2 = ("nan",) * 4, ("nan",) * 2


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
        self.truth_score = None  # the flight loop's (flightctl.state_source.TruthScore): estimation errors

    def write_step(self, t, sample, out, controller, commands, latency_us, mode) -> None:
        """One row: the state, the references and the controller's status() (NaN for a part the
        controller does not have: no NN + DO in the PID baseline, no translational loop with TRN_EN 0)."""
        status = controller.status()
        p = sample.measurement.position
        st, trn = status.inner, status.translational
        if st is not None and st.observer_error:
            inner = [*(a + b for a, b in zip(out.xi, st.observer_error)), *st.filtered_error,
                     *st.filtered_observer_error, *st.nn_estimate, *st.disturbance_estimate, st.weight_norm]
        else:
            inner = [*NAN4 * len(INNER_SIGNALS), "nan"]
        if trn is not None and trn.observer_error:
            outer = [*trn.observer_error, *trn.filtered_error, *trn.filtered_observer_error, *trn.nn_estimate,
                     *trn.disturbance_estimate, trn.weight_norm]
        else:
            outer = [*NAN2 * len(TRN_SIGNALS), "nan"]
        self._csv.writerow([
            f"{t:.6f}", sample.time_usec, *p, *out.reference.position, *out.xi,
            *out.attitude_reference.xi, *inner, *outer,
            *out.thrusts, *commands, int(out.saturated), f"{latency_us:.1f}", str(mode), *self._estimation_errors()])

    def _estimation_errors(self):
        """The newest estimate-against-truth errors (m, m, deg, deg), NaN without a truth."""
        errors = self.truth_score.last_errors if self.truth_score is not None else None
        return NAN4 if errors is None else tuple(f"{e:.5f}" for e in errors)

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
