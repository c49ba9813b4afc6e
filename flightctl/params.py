"""Parameter registry shared by flightctl and sim_bridge (README "Parameters").

Every parameter is declared once as a :class:`Param`; a :class:`ParamSet` holds the current
values and validates every write (from code, a file or MAVLink).  A rejected write changes
nothing, and files and multi-value updates are all-or-nothing.  ``version`` increases whenever
a value actually changes, so a control loop recomputes its derived gains at one point.

File formats, detected from the first data line (or forced with ``fmt=``):

* ``qgc``: QGroundControl ``.params``, ``vehicle-id component-id NAME value type`` (tabs; any
  whitespace accepted).  Type checking is strict, as PX4 does it: a REAL32 parameter needs type
  9; an INT32 parameter needs an integer type code (1..8, UINT8..INT64), and type 9 is refused.
* ``mp``: Mission Planner, ``NAME,value``  (any line containing a comma selects it).
* ``mavproxy``: MAVProxy, ``NAME value``.

``#`` starts a comment everywhere.  Values travel on MAVLink as float32: see :meth:`ParamSet.to_wire`
and :meth:`ParamSet.from_wire` (INT32 encoded as PX4 does, PARAM_ENCODE_BYTEWISE: the integer's
four bytes in the float field, see :func:`int_to_wire`).
"""
from __future__ import annotations

import math
import numbers
import os
import re
import struct
from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

Value = int | float

NAME_RE = re.compile(r"[A-Z][A-Z0-9]*_[A-Z0-9_]+")
NAME_MAX = 16  # MAVLink param_id is char[16]
INT_LIMIT = 2 ** 24  # INT32 travel as float32: exact below 2^24
FLT_MAX = 3.4028234663852886e38
PTYPES = ("REAL32", "INT32")
MAV_REAL32, MAV_INT32 = 9, 6
MAV_INT_CODES = frozenset(range(1, 9))  # MAV_PARAM_TYPE UINT8 .. INT64
NUMBER_RE = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?|[+-]?(nan|inf|infinity)", re.I)
FORMATS = ("qgc", "mavproxy", "mp")

MAX_PARAM_FILE_BYTES = 1_000_000  # a parameter file of every parameter is about 20 kB


class ParamError(ValueError):
    """A rejected parameter write; ``errors`` lists every reason (one per value)."""

    def __init__(self, errors: str | Sequence[str]):
        self.errors = [errors] if isinstance(errors, str) else list(errors)
        super().__init__("; ".join(self.errors))


class ParamFileError(ParamError):
    """A parameter file that was refused; ``errors`` is a list of ``(line, reason)``."""

    def __init__(self, path: str | os.PathLike, errors: Sequence[tuple[int, str]]):
        self.path = os.fspath(path)
        self.errors = list(errors)
        lines = [f"{self.path}:{n}: {why}" for n, why in self.errors]
        if len(lines) == 1:  # one line, as every other bad input
            ValueError.__init__(self, f"{lines[0]} (nothing applied)")
        else:
            ValueError.__init__(self, f"{len(lines)} errors, nothing applied:\n" + "\n".join(lines))


def f32(x: float) -> float:
    """``x`` rounded to the nearest float32 (as it travels on MAVLink)."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def int_to_wire(value: int) -> float:
    """An INT32 parameter as PARAM_VALUE / PARAM_SET carry it from PX4: its four bytes read as a
    float32 (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE; small integers are denormal floats).
    Exact both ways for every int32 but the signalling-NaN bit patterns (a Python float quiets
    them); the declared ranges stay in [0, 0x7F800000], below every NaN pattern."""
    return struct.unpack("<f", struct.pack("<i", value))[0]


def wire_to_int(value: float) -> int:
    """The INT32 whose bytes the float32 ``value`` carries (the inverse of :func:`int_to_wire`)."""
    return struct.unpack("<i", struct.pack("<f", value))[0]


def _is_number(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _finite(v) -> bool:
    """True for a finite real (a huge int that no float holds counts as not finite)."""
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def format_value(p: "Param", v: Value) -> str:
    """Text for a value in files and docs: integers plain, floats by ``repr`` (round trip exact)."""
    return str(int(v)) if p.ptype == "INT32" else repr(float(v))


@dataclass(frozen=True)
class Param:
    """One declared parameter.  ``unit`` is required, ``"-"`` meaning dimensionless; ``group``
    defaults to the name's prefix (``NDO`` for ``NDO_K1``).  ``reboot_required`` parameters (network
    size, loop rate) cannot change while armed.  Invalid declarations raise ``ValueError``."""

    name: str
    ptype: str
    default: Value
    min: Value
    max: Value
    unit: str
    short: str
    long: str = ""
    group: str = ""
    reboot_required: bool = False

    def __post_init__(self):
        n = self.name
        if not isinstance(n, str) or len(n) > NAME_MAX or not NAME_RE.fullmatch(n):
            raise ValueError(f"parameter name {n!r}: want GROUP_NAME, upper case letters, digits and"
                             f" '_', at most {NAME_MAX} characters")
        object.__setattr__(self, "group", self.group or n.split("_")[0])
        if not n.startswith(self.group + "_"):
            raise ValueError(f"{n}: name must start with its group prefix '{self.group}_'")
        if self.ptype not in PTYPES:
            raise ValueError(f"{n}: ptype {self.ptype!r} is not one of {PTYPES}")
        if not (isinstance(self.unit, str) and self.unit.strip()):
            raise ValueError(f"{n}: unit is required (use '-' for dimensionless)")
        if not (isinstance(self.short, str) and self.short.strip()) or "\n" in self.short:
            raise ValueError(f"{n}: short description is required and must be one line")
        for field in ("default", "min", "max"):
            v = getattr(self, field)
            if not _is_number(v) or not _finite(v):
                raise ValueError(f"{n}: {field} {str(v)[:20]} is not a finite number")
            if self.ptype == "INT32":
                if v != int(v) or abs(v) >= INT_LIMIT:
                    raise ValueError(f"{n}: INT32 {field} {v!r} must be an integer with |v| < 2**24")
                object.__setattr__(self, field, int(v))
            else:
                if abs(v) > FLT_MAX:
                    raise ValueError(f"{n}: {field} {v!r} does not fit a float32")
                object.__setattr__(self, field, float(v))
        if self.min > self.max:
            raise ValueError(f"{n}: min {self.min} above max {self.max}")
        if not self.min <= self.default <= self.max:
            raise ValueError(f"{n}: default {self.default} outside [{self.min}, {self.max}]")

    @property
    def mav_type(self) -> int:
        """MAV_PARAM_TYPE code: 9 (REAL32) or 6 (INT32)."""
        return MAV_REAL32 if self.ptype == "REAL32" else MAV_INT32

    def coerce(self, value) -> Value:
        """``value`` as this parameter stores it, or ``ParamError`` (armed state not considered)."""
        if not _is_number(value):
            raise ParamError(f"{self.name}: {value!r} is not a number")
        if not _finite(value):
            raise ParamError(f"{self.name}: value {str(value)[:20]} is not finite")
        if self.ptype == "INT32":
            if value != int(value):
                raise ParamError(f"{self.name}: INT32 value {value} is not an integer")
            value = int(value)
        else:
            value = float(value)
        if not self.min <= value <= self.max:
            raise ParamError(f"{self.name}: value {format_value(self, value)} out of range"
                             f" [{format_value(self, self.min)}, {format_value(self, self.max)}]")
        return value


def real_param(name, default, lo, hi, unit, short, long="", reboot=False) -> "Param":
    """A REAL32 declaration, in the order a declaration table reads: name, default, min, max, unit, text."""
    return Param(name, "REAL32", default, lo, hi, unit, short, long, reboot_required=reboot)


def int_param(name, default, lo, hi, unit, short, long="", reboot=False) -> "Param":
    """An INT32 declaration (values travel as floats on MAVLink: keep them below 2**24)."""
    return Param(name, "INT32", default, lo, hi, unit, short, long, reboot_required=reboot)


class ParamSet:
    """Current values of a sequence of declarations, starting at the defaults.

    Indices (for PARAM_VALUE's ``param_index``) follow the declaration order and never change.
    """

    def __init__(self, decls: Iterable[Param]):
        self._decls: tuple[Param, ...] = tuple(decls)
        self._index: dict[str, int] = {}
        for i, p in enumerate(self._decls):
            if not isinstance(p, Param):
                raise TypeError(f"not a Param declaration: {p!r}")
            if p.name in self._index:
                raise ValueError(f"parameter {p.name} declared twice")
            self._index[p.name] = i
        self._values: dict[str, Value] = {p.name: p.default for p in self._decls}
        self._version = 0

    @property
    def version(self) -> int:
        """Increases whenever a value changes; compare with the last one seen to detect changes."""
        return self._version

    # --- reading -----------------------------------------------------------------------------
    def decl(self, name: str) -> Param:
        """The declaration of ``name`` (``KeyError`` if unknown)."""
        try:
            return self._decls[self._index[name]]
        except KeyError:
            raise KeyError(f"unknown parameter {name!r}") from None

    @property
    def decls(self) -> tuple[Param, ...]:
        return self._decls

    def get(self, name: str) -> Value:
        return self._values[self.decl(name).name]

    __getitem__ = get

    def __contains__(self, name) -> bool:
        return name in self._index

    def __len__(self) -> int:
        return len(self._decls)

    def names(self) -> list[str]:
        """Names in declaration order."""
        return [p.name for p in self._decls]

    def index(self, name: str) -> int:
        return self._index[self.decl(name).name]

    def by_index(self, i: int) -> Param:
        """Declaration at stable index ``i`` (``IndexError`` outside ``0 .. len-1``)."""
        if not 0 <= i < len(self._decls):
            raise IndexError(f"parameter index {i} outside 0..{len(self._decls) - 1}")
        return self._decls[i]

    def vector(self, prefix: str, suffixes: Sequence[str]) -> tuple[Value, ...]:
        """Values of ``PREFIX_SUFFIX`` for each suffix, e.g. ``vector("NDO_LAM1", ("Z", "PHI"))``."""
        return tuple(self.get(f"{prefix}_{s}") for s in suffixes)

    def as_dict(self) -> dict[str, Value]:
        return dict(self._values)

    def defaults(self) -> dict[str, Value]:
        return {p.name: p.default for p in self._decls}

    def diff(self, other: "ParamSet | Mapping[str, Value]") -> dict[str, tuple]:
        """``{name: (mine, theirs)}`` for every name of ``other`` whose value differs (``mine`` is
        ``None`` for a name this set does not declare)."""
        theirs = other.as_dict() if isinstance(other, ParamSet) else dict(other)
        return {n: (self._values.get(n), v) for n, v in theirs.items() if self._values.get(n) != v}

    def copy(self) -> "ParamSet":
        new = ParamSet(self._decls)
        new._values = dict(self._values)
        new._version = self._version
        return new

    # --- writing -----------------------------------------------------------------------------
    def check(self, name: str, value, armed: bool = False) -> Value:
        """The value ``set`` would store, or ``ParamError`` with the reason; changes nothing."""
        if name not in self._index:
            raise ParamError(f"unknown parameter {name!r}")
        p = self._decls[self._index[name]]
        v = p.coerce(value)
        if armed and p.reboot_required and v != self._values[name]:
            raise ParamError(f"{name}: cannot change while armed (reboot required)")
        return v

    def set(self, name: str, value, armed: bool = False) -> Value:
        """Validate and store one value; return the stored value.  Re-writing the current value is
        accepted (also while armed) and does not count as a change."""
        v = self.check(name, value, armed)
        if v != self._values[name]:
            self._values[name] = v
            self._version += 1
        return v

    def update(self, values: Mapping[str, Value], armed: bool = False) -> dict[str, Value]:
        """Validate every value first, then apply all or none (``ParamError`` lists every
        refusal).  Return ``{name: new value}`` for those that changed."""
        checked, errors = {}, []
        for name, value in values.items():
            try:
                checked[name] = self.check(name, value, armed)
            except ParamError as e:
                errors.extend(e.errors)
        if errors:
            raise ParamError(errors)
        changed = {n: v for n, v in checked.items() if self._values[n] != v}
        if changed:
            self._values.update(changed)
            self._version += 1
        return changed

    # --- MAVLink float32 encoding ------------------------------------------------------------
    def to_wire(self, name: str) -> float:
        """Current value as the float32 PARAM_VALUE carries (INT32: its bytes, :func:`int_to_wire`)."""
        if self.decl(name).ptype == "INT32":
            return int_to_wire(int(self.get(name)))
        return f32(float(self.get(name)))

    def from_wire(self, name: str, value: float) -> Value:
        """Decode a PARAM_SET float32 into the value to pass to :meth:`set`.

        REAL32: the shortest decimal that rounds to the same float32 (0.1f -> 0.1), snapped to the
        current value, ``min`` or ``max`` when it rounds like them, so echoing a value back changes
        nothing and the range ends stay reachable.  INT32: the integer whose bytes the float
        carries (:func:`wire_to_int`)."""
        p = self.decl(name)
        if p.ptype == "INT32":
            return wire_to_int(value)
        if not math.isfinite(value) or abs(value) > FLT_MAX:
            return value
        x = f32(value)
        for ref in (self._values[name], p.min, p.max):
            if f32(ref) == x:
                return ref
        for digits in range(1, 10):  # 9 significant digits always identify a float32
            if f32(short := float(f"{x:.{digits}g}")) == x:
                return short
        return x

    # --- files -------------------------------------------------------------------------------
    def load_file(self, path, armed: bool = False, fmt: str | None = None,
                  compid: int | None = None) -> dict[str, Value]:
        """Parse and validate a parameter file without applying it: ``{name: value}`` for each
        line.  Every problem is collected and raised at once as :class:`ParamFileError`.  The
        file is UTF-8, with or without a byte-order mark; with ``compid``, a QGC line for another
        component is refused (a sim_bridge file, component 200, given to flightctl, 1)."""
        values, lines, errors = {}, {}, []
        with open(path, "rb") as f:
            data = f.read(MAX_PARAM_FILE_BYTES + 1)  # bounded: /dev/zero, or a disk image given by mistake
        if len(data) > MAX_PARAM_FILE_BYTES:
            raise ParamFileError(path, [(1, f"larger than {MAX_PARAM_FILE_BYTES // 1_000_000} MB: not a parameter file")])
        try:
            text = data.decode("utf-8-sig")
        except UnicodeDecodeError as e:
            line = data.count(b"\n", 0, e.start) + 1
            raise ParamFileError(path, [(line, f"not a text parameter file (byte 0x{data[e.start]:02x} is not "
                                               "UTF-8)")]) from None
        rows = [(n, line.split("#", 1)[0].strip()) for n, line in enumerate(text.splitlines(), 1)]
        rows = [(n, text) for n, text in rows if text]
        if not rows:
            raise ParamFileError(path, [(1, "no parameters in the file (empty, or comments only)")])
        fmt = fmt or next((s for s in map(_shape, (t for _, t in rows)) if s), "mavproxy")
        if fmt not in FORMATS:
            raise ValueError(f"unknown parameter file format {fmt!r}; one of {FORMATS}")
        for n, text in rows:
            try:
                name, value = self._parse_line(text, fmt, compid)
                if name in lines:
                    raise ParamError(f"{name}: duplicate, first set on line {lines[name]}")
                lines[name] = n
                values[name] = self.check(name, value, armed)
            except ParamError as e:
                errors.extend((n, why) for why in e.errors)
        if errors:
            raise ParamFileError(path, errors)
        return values

    def load(self, path, armed: bool = False, fmt: str | None = None, compid: int | None = None) -> dict[str, Value]:
        """Load a file all-or-nothing; return ``{name: new value}`` for what changed."""
        return self.update(self.load_file(path, armed, fmt, compid), armed)

    def _parse_line(self, text: str, fmt: str, expected_compid: int | None = None) -> tuple[str, float]:
        if fmt == "qgc":
            fields = text.split()
            if len(fields) != 5:
                raise ParamError(f"malformed line: want 5 fields 'vehicle-id component-id NAME"
                                 f" value type' (QGC format), got {len(fields)}")
            sysid, compid, name, value, code = fields
            if not (sysid.isdigit() and compid.isdigit()):
                raise ParamError("malformed line: vehicle and component ids must be integers")
            if expected_compid is not None and int(compid) != expected_compid:
                owner = {1: "flightctl's (the autopilot)", 200: "sim_bridge's"}.get(int(compid), "another component's")
                raise ParamError(f"component {compid}: a parameter of {owner}, this program's are "
                                 f"component {expected_compid}")
            if not code.isdigit() or int(code) not in MAV_INT_CODES | {MAV_REAL32}:
                raise ParamError(f"malformed line: unknown MAV_PARAM_TYPE {code!r}")
        else:
            fields = text.split(",") if fmt == "mp" else text.split()
            want = "NAME,value (Mission Planner" if fmt == "mp" else "NAME value (MAVProxy"
            if len(fields) != 2:
                raise ParamError(f"malformed line: want {want} format), got {len(fields)} fields")
            name, value, code = fields[0].strip(), fields[1].strip(), None
        if not NUMBER_RE.fullmatch(value):
            raise ParamError(f"malformed line: {name}: value {value!r} is not a number")
        if name in self._index and code is not None:
            p = self.decl(name)
            ok = int(code) == MAV_REAL32 if p.ptype == "REAL32" else int(code) in MAV_INT_CODES
            if not ok:
                raise ParamError(f"{name}: wrong type: file says MAV_PARAM_TYPE {code},"
                                 f" declared {p.ptype} ({p.mav_type})")
        number = float(value)
        if not math.isfinite(number):  # named as the file writes it (1e400 is no "inf" there)
            raise ParamError(f"{name}: value {value[:20]} is not finite")
        return name, number

    def save_qgc(self, path, sysid: int = 1, compid: int = 1, header: str = "") -> None:
        """Write QGroundControl ``.params`` (tab-separated; values round trip exactly)."""
        head = [f"Onboard parameters for Vehicle {sysid}", *header.splitlines(),
                "", "Vehicle-Id Component-Id Name Value Type"]
        _write(path, head, (f"{sysid}\t{compid}\t{p.name}\t{format_value(p, self._values[p.name])}"
                            f"\t{p.mav_type}" for p in self._decls))

    def save_mavproxy(self, path, header: str = "") -> None:
        """Write MAVProxy ``NAME value`` lines."""
        _write(path, header.splitlines(),
               (f"{p.name:<16} {format_value(p, self._values[p.name])}" for p in self._decls))

    def save_mission_planner(self, path, header: str = "") -> None:
        """Write Mission Planner ``NAME,value`` lines."""
        _write(path, header.splitlines(),
               (f"{p.name},{format_value(p, self._values[p.name])}" for p in self._decls))


def _shape(text: str) -> str | None:
    """File format a data line looks like, or None if it looks like none: two leading integers
    make a QGC line, whatever its column count (so a short one is diagnosed as QGC)."""
    fields = text.split()
    if "," in text:
        return "mp"
    if len(fields) >= 3 and fields[0].isdigit() and fields[1].isdigit():
        return "qgc"
    return "mavproxy" if len(fields) == 2 else None


def _write(path, comments: Iterable[str], rows: Iterable[str]) -> None:
    """Write comment lines and data rows atomically (temporary file, then rename)."""
    text = "".join(f"# {c}".rstrip() + "\n" for c in comments) + "".join(r + "\n" for r in rows)
    directory = os.path.dirname(os.fspath(path)) or "."
    if not os.path.isdir(directory):
        raise FileNotFoundError(f"{os.fspath(path)}: directory {directory} does not exist")
    tmp = f"{os.fspath(path)}.tmp"
    with open(tmp, "w", encoding="utf-8", newline="\n") as f:
        f.write(text)
    os.replace(tmp, path)


def markdown_table(decls: Iterable[Param] | ParamSet, title: str = "") -> str:
    """Markdown docs: a ``##`` section per group (in declaration order) with a table of name,
    default, range, unit and description."""
    decls = decls.decls if isinstance(decls, ParamSet) else tuple(decls)
    groups: dict[str, list[Param]] = {}
    for p in decls:
        groups.setdefault(p.group, []).append(p)
    out = [f"# {title}", ""] if title else []
    for group, ps in groups.items():
        out += [f"## {group}", "", "| Name | Type | Default | Range | Unit | Description |",
                "|---|---|---|---|---|---|"]
        for p in ps:
            text = f"{p.short.rstrip('.')}. {p.long.strip()}" if p.long.strip() else p.short
            if p.reboot_required:
                text += " *Cannot change while armed.*"
            text = text.replace("|", "\\|").replace("\n", " ")
            out.append(f"| `{p.name}` | {p.ptype} | {format_value(p, p.default)} |"
                       f" {format_value(p, p.min)} .. {format_value(p, p.max)} | {p.unit} | {text} |")
        out.append("")
    return "\n".join(out)
