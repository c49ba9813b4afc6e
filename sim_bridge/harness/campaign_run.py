"""Flying a campaign: one flight on a worker, the append-only results file, the Dask executor.

The results file (``results.jsonl``) starts with a header line holding the spec's fingerprint,
then one JSON line per finished flight, written and flushed as each result arrives (in arrival
order).  Starting the same campaign again reads it, drops a line cut short by a kill, and flies
only the flights whose ``variant/sample`` key is not there yet.

Each result also carries ``code``: a hash of the source of the project modules the worker that
flew it had loaded (:func:`code_version`).  A flight's result is a function of its inputs *and*
of that code, so a campaign resumed after the code changed (or run on workers started before a
change) would mix two versions; the command warns when the stored results do.
"""
from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import math
import os
import socket
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from flightctl.trajectory import make_trajectory

from .campaign_plan import Flight
from .runner import run_flight

RESULTS_FORMAT = 1
TRACE_POINTS = 1500  # worst-flight traces are decimated to about this many samples
PACKAGES = ("flightctl", "sim_bridge")
# driver-side modules that only shape the tables and figures from stored results
REPORT_ONLY = ("sim_bridge/harness/campaign.py", "sim_bridge/harness/campaign_report.py")


# --- one flight (runs on a worker) --------------------------------------------------------------
@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """Hash of the source files of the project modules loaded in this process (called after a
    flight: what flew it), without the report-only modules; computed once per process, so a
    long-lived worker reports the code it imported, not what is on disk later."""
    root = Path(__file__).resolve().parents[2]  # the project: flightctl/ and sim_bridge/ below it
    files = set()
    for module in list(sys.modules.values()):
        name = getattr(module, "__file__", None)
        if not name:
            continue
        path = Path(name).resolve()
        try:
            rel = path.relative_to(root).as_posix()
        except ValueError:
            continue
        if rel.split("/", 1)[0] in PACKAGES and rel.endswith(".py") and rel not in REPORT_ONLY:
            files.add(rel)
    digest = hashlib.sha256()
    for rel in sorted(files):
        digest.update(rel.encode() + b"\0" + (root / rel).read_bytes() + b"\0")
    return digest.hexdigest()[:12]


def fly(flight: Flight, trace: bool = False) -> dict:
    """Fly one flight on the in-process runner and return its metrics (and, with ``trace``, the
    decimated true position, reference and error for the worst-flight figure)."""
    started = time.perf_counter()
    trajectory = make_trajectory(flight.trajectory, **flight.trajectory_options)
    # the recording (about 10 % more time) only for a worst flight's figure
    result = run_flight(flight.ctrl, flight.sim, trajectory, control_rate_hz=flight.control_rate_hz,
                        duration=flight.duration, record=trace, start=flight.start,
                        wind_options=flight.wind_options, initial_offset=flight.initial_offset,
                        controller=flight.controller, px4_gains=flight.px4_gains)
    touchdown = None if result.touchdown is None else float(result.touchdown.vertical_speed)
    metrics = {
        "rmse_position": float(result.rmse_position),
        "rmse_xi": float(result.rmse_xi),
        "max_error": float(result.max_position_error),
        "saturation_fraction": float(result.saturation_fraction),
        "diverged": bool(result.diverged),
        "touchdown_speed": touchdown,
        "rms_thrust_change": float(result.rms_thrust_change),
    }
    out = {"variant": flight.variant, "sample": flight.sample, "metrics": metrics,
           "flown_s": float(result.duration_s), "elapsed_s": time.perf_counter() - started,
           "worker": f"{socket.gethostname()}:{os.getpid()}", "code": code_version()}
    if trace:
        rec = result.record
        error = np.linalg.norm(rec["position"] - rec["position_ref"], axis=1)
        step = max(1, len(error) // TRACE_POINTS)
        out["trace"] = {"t": rec["t"][::step, 0], "position": rec["position"][::step],
                        "position_ref": rec["position_ref"][::step], "error": error[::step]}
    return out


# --- results file ---------------------------------------------------------------------------------
class ResultsFileError(RuntimeError):
    pass


class ResultStore:
    """Append-only JSON-lines results of one campaign (module docstring)."""

    def __init__(self, path: Path, header: dict, fresh: bool = False):
        self.path = Path(path)
        self.header = dict(header, format=RESULTS_FORMAT)
        self.done: dict[str, dict] = {}
        self.dropped = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if fresh and self.path.exists():
            self.path.unlink()
        if self.path.exists():
            self._resume()
        else:
            with open(self.path, "w", encoding="utf-8") as f:
                f.write(json.dumps(self.header) + "\n")
        self._file = open(self.path, "a", encoding="utf-8")

    def _resume(self) -> None:
        with open(self.path, "rb") as f:
            data = f.read()
        if data and not data.endswith(b"\n"):  # a kill cut the last line short: drop it
            cut = data.rfind(b"\n") + 1
            self.dropped += 1
            with open(self.path, "r+b") as f:
                f.truncate(cut)
            data = data[:cut]
        lines = data.decode("utf-8").splitlines()
        try:
            header = json.loads(lines[0]) if lines else None
        except json.JSONDecodeError:
            header = None
        if not isinstance(header, dict) or "fingerprint" not in header:
            raise ResultsFileError(f"{self.path} is not a campaign results file; use --fresh to "
                                   "overwrite it or choose another --out")
        if header.get("fingerprint") != self.header["fingerprint"]:
            raise ResultsFileError(
                f"{self.path} holds results of another spec or mode (fingerprint "
                f"{header.get('fingerprint')}, this run {self.header['fingerprint']}): use --fresh "
                "to discard them or choose another --out")
        for n, line in enumerate(lines[1:], 2):
            try:
                row = json.loads(line)
                self.done[f"{row['variant']}/{row['sample']}"] = row
            except (json.JSONDecodeError, KeyError, TypeError):
                raise ResultsFileError(f"{self.path}:{n}: not a result line; use --fresh to "
                                       "start again") from None

    def add(self, row: dict) -> None:
        key = f"{row['variant']}/{row['sample']}"
        self._file.write(json.dumps(row) + "\n")
        self._file.flush()
        self.done[key] = row

    def close(self) -> None:
        self._file.close()


# --- progress -------------------------------------------------------------------------------------
class Progress:
    """A one-line progress bar on stderr (a line every 10 % when stderr is not a terminal)."""

    def __init__(self, total: int, done: int = 0, stream=None, enabled: bool = True,
                 what: str = "flights"):
        self.total, self.done, self.start_done = total, done, done
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.what = what
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.started = time.monotonic()
        self._last_decile = -1
        self._shown = None  # the count of the last line written
        self.errors = 0
        self.show()

    def update(self, n: int = 1, error: bool = False) -> None:
        self.done += n
        self.errors += error
        self.show()

    def show(self, final: bool = False) -> None:
        if not self.enabled:
            return
        frac = self.done / self.total if self.total else 1.0
        decile = int(frac * 10)
        if not self.tty and not final and decile == self._last_decile:
            return
        self._last_decile = decile
        elapsed = time.monotonic() - self.started
        new = self.done - self.start_done
        rate = new / elapsed if elapsed > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else math.nan
        bar = "#" * int(frac * 30) + "-" * (30 - int(frac * 30))
        resumed = f", {self.start_done} resumed" if self.start_done else ""
        errors = f", {self.errors} errors" if self.errors else ""
        text = (f"[{bar}] {self.done}/{self.total} {self.what}{resumed}{errors}  {rate:.2f}/s  "
                f"elapsed {_clock(elapsed)}  eta {_clock(eta)}")
        self.stream.write(("\r" + text + "\033[K") if self.tty else text + "\n")
        self.stream.flush()
        self._shown = self.done

    def close(self) -> None:
        """The last count, on a terminal and, when it moved since its last line, in a log too (a
        --limit run that stops inside a decile)."""
        if not self.enabled:
            return
        if self.tty:
            self.show(final=True)
            self.stream.write("\n")
            self.stream.flush()
        elif self._shown != self.done:
            self.show(final=True)


def _clock(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--"
    m, s = divmod(int(round(seconds)), 60)
    return f"{m // 60}:{m % 60:02d}:{s:02d}" if m >= 60 else f"{m}:{s:02d}"


# --- Dask -----------------------------------------------------------------------------------------
def cores() -> int:
    """CPU cores this process may use (the default number of LocalCluster workers)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


@contextlib.contextmanager
def dask_client(scheduler: str | None, workers: int | None, log=print):
    """A Client on ``scheduler`` (an existing cluster, left running), or on a LocalCluster of
    ``workers`` single-threaded worker processes (default one per core) that is closed on exit."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise RuntimeError("campaigns need dask.distributed: pip install -e '.[campaign]'") from None

    if scheduler:
        client = Client(scheduler, timeout="20s")
        try:
            n = len(client.scheduler_info().get("workers", {}))
            log(f"dask: scheduler {scheduler}, {n} workers")
            yield client
        finally:
            client.close()
        return
    n = workers or cores()
    # the worker processes are started with SIGINT ignored, which they inherit: a Ctrl-C reaches the
    # whole process group, and only this driver is to act on it (it stops, says what is stored and
    # exits 130); workers that died of it filled the terminal with the nannies' tracebacks
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        # loopback only, the scheduler's HTTP routes (health, metrics) too, on a free port (not 8787)
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address="127.0.0.1:0", silence_logs=40)
    finally:
        if main:
            signal.signal(signal.SIGINT, previous)
    with cluster, Client(cluster) as client:
        log(f"dask: LocalCluster of {n} worker process{'es' if n != 1 else ''} at {cluster.scheduler_address}")
        yield client


def fly_all(client, flights: list[Flight], store: ResultStore, progress: Progress,
            limit: int | None = None, log=print) -> list[tuple[Flight, str]]:
    """Fly every flight not in ``store`` on ``client``; store each result as it arrives.
    Returns the flights that raised, with their error text (not stored, so a rerun retries them)."""
    from distributed import as_completed

    pending = [f for f in flights if f.key not in store.done]
    if limit is not None:
        pending = pending[:limit]
    if not pending:
        return []
    futures = client.map(fly, pending, pure=False)
    by_future = dict(zip(futures, pending))
    errors = []
    try:
        for future in as_completed(futures):
            flight = by_future[future]
            try:
                row = future.result()
            except Exception as e:  # a flight that raises is reported, not stored
                errors.append((flight, f"{type(e).__name__}: {e}"))
                progress.update(error=True)
                continue
            store.add(row)
            progress.update()
    finally:
        unfinished = [f for f in futures if not f.done()]
        if unfinished:
            client.cancel(unfinished)
    return errors


def fly_traces(client, flights: list[Flight], done: dict, log=print) -> dict[str, dict]:
    """Fly ``flights`` again with traces and return key -> trace.  Flights are deterministic, so
    each must reproduce its stored metrics; one that does not is reported (the code changed
    since it was stored, or something in a flight is not seeded)."""
    if not flights:
        return {}
    futures = client.map(fly, flights, trace=True, pure=False)
    traces = {}
    for f, r in zip(flights, client.gather(futures)):
        traces[f.key] = r["trace"]
        stored = done[f.key]["metrics"]
        if any(stored.get(k) != v for k, v in r["metrics"].items() if k in stored):
            log(f"warning: flight {f.key} flown again for its trace does not reproduce its stored "
                f"metrics (rmse_position {stored['rmse_position']!r} stored, "
                f"{r['metrics']['rmse_position']!r} now; code {done[f.key].get('code')} stored, "
                f"{r['code']} now)")
    return traces
