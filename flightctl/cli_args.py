"""Command-line argument types and checks shared by every program of the project.

Each type raises ``argparse.ArgumentTypeError`` with a one-line reason, so argparse prints
``PROG: error: argument --udp: ...`` and exits 2; the output-path checks raise ``UsageError`` for
the programs to print the same way before any work is done (a flight is never flown to find its
summary file cannot be written).
"""
from __future__ import annotations

import argparse
import math
import os
from pathlib import Path


class UsageError(ValueError):
    """A bad input found after parsing (exit status 2, one line)."""


class ArgumentParser(argparse.ArgumentParser):
    """argparse with a one-line error: ``PROG: error: MESSAGE (PROG --help)``, exit status 2
    (argparse's own prints the whole usage first, which buries the line that matters)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def port(text: str) -> int:
    """A UDP/TCP port, 1-65535."""
    value = _int(text, "a port")
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 1-65535, not {value}")
    return value


def port_or_zero(text: str) -> int:
    """A port, or 0 for off."""
    value = _int(text, "a port")
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 1-65535 (or 0: off), not {value}")
    return value


def positive(text: str) -> float:
    """A finite number > 0."""
    value = _float(text)
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f"must be > 0, not {text}")
    return value


def non_negative(text: str) -> float:
    value = _float(text)
    if not value >= 0.0:
        raise argparse.ArgumentTypeError(f"must be >= 0, not {text}")
    return value


def count(text: str) -> int:
    """A whole number >= 0."""
    value = _int(text, "a whole number")
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, not {value}")
    return value


def positive_count(text: str) -> int:
    value = _int(text, "a whole number")
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, not {value}")
    return value


def host_port(text: str) -> tuple[str, int]:
    """HOST:PORT (an IPv4 address or a name, and a port)."""
    host, sep, port_text = text.rpartition(":")
    if not sep or not host:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT (e.g. 127.0.0.1:4560), got {text!r}")
    return host, port(port_text)


def scheduler_address(text: str) -> str:
    """A Dask scheduler address, tcp://HOST:PORT (or tls://)."""
    scheme, sep, rest = text.partition("://")
    if not sep or scheme not in ("tcp", "tls"):
        raise argparse.ArgumentTypeError(f"expected tcp://HOST:PORT, got {text!r}")
    host_port(rest)  # raises with the reason
    return text


def _int(text: str, what: str) -> int:
    try:
        return int(text, 10)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None


def _float(text: str) -> float:
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, not {text}")
    return value


# --- output paths, checked before any work ------------------------------------------------------

def _nearest_existing(p: Path) -> Path:
    for ancestor in (p, *p.parents):
        if ancestor.exists():
            return ancestor
    return Path(".")


def check_output_file(option: str, path, make_parents: bool = False) -> Path:
    """A file we will write: not a directory, its directory exists (or, with ``make_parents``,
    can be made: the nearest existing ancestor is a writable directory) and is writable."""
    p = Path(path)
    if p.is_dir():
        raise UsageError(f"{option} {path}: is a directory, expected a file")
    parent = p.parent if str(p.parent) else Path(".")
    if make_parents and not parent.exists():
        base = _nearest_existing(parent)
        if not base.is_dir() or not os.access(base, os.W_OK):
            raise UsageError(f"{option} {path}: cannot create directory {parent} ({base} is not a writable directory)")
        return p
    if not parent.is_dir():
        raise UsageError(f"{option} {path}: {parent} " + ("is not a directory" if parent.exists() else "does not exist"))
    if not os.access(parent, os.W_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise UsageError(f"{option} {path}: not writable")
    return p


def check_output_dir(option: str, path, fresh: bool = False) -> Path:
    """A directory we will write into: not an existing file; with ``fresh``, empty or new (a log
    is never mixed with an older one)."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise UsageError(f"{option} {path}: is a file, expected a directory")
    if p.is_dir():
        if fresh and any(p.iterdir()):
            raise UsageError(f"{option} {path}: not empty (an earlier log is not overwritten); "
                             "give a new directory")
        if not os.access(p, os.W_OK):
            raise UsageError(f"{option} {path}: not writable")
    else:
        base = _nearest_existing(p)
        if not base.is_dir() or not os.access(base, os.W_OK):
            raise UsageError(f"{option} {path}: cannot be created ({base} is not a writable directory)")
    return p


def check_input_file(option: str, path) -> Path:
    p = Path(path)
    if not p.exists():
        raise UsageError(f"{option} {path}: no such file")
    if p.is_dir():
        raise UsageError(f"{option} {path}: is a directory, expected a file")
    if not os.access(p, os.R_OK):
        raise UsageError(f"{option} {path}: not readable")
    return p


def check_paths(ap, inputs=(), output_files=(), output_dirs=()) -> None:
    """Every path option checked before any work: ``(option, path)`` pairs (None: not given).
    Output files may be in directories still to be made.  A bad one ends the program through
    ``ap.error`` (one line, exit status 2)."""
    try:
        for option, path in inputs:
            if path is not None:
                check_input_file(option, path)
        for option, path in output_files:
            if path is not None:
                check_output_file(option, path, make_parents=True)
        for option, path in output_dirs:
            if path is not None:
                check_output_dir(option, path)
    except UsageError as exc:
        ap.error(str(exc))


def json_safe(value):
    """``value`` with every non-finite float made None: JSON has no NaN or infinity (a strict
    parser refuses Python's), and a figure that is not a number is no figure."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def write_text_atomically(path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file: never a half-written file.  Missing
    directories are made (check_paths allowed them: ``make_parents``)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, p)
