"""Parameter registry: declarations, validated writes, files, docs and float32 encoding."""
import math

import pytest

from flightctl.param_decls import DECLARATIONS
from flightctl.params import (MAV_INT32, MAV_REAL32, Param, ParamError, ParamFileError, ParamSet, f32, int_to_wire,
                              markdown_table, wire_to_int)

pytestmark = pytest.mark.unit

DECLS = (
    Param("NDO_K1", "REAL32", 2.0, 0.0, 100.0, "1/s", "Observer gain k1"),
    Param("NDO_LAM1_Z", "REAL32", 0.1, 0.0, 10.0, "1/s", "lambda1, z axis"),
    Param("NDO_LAM1_PHI", "REAL32", 0.2, 0.0, 10.0, "1/s", "lambda1, roll axis"),
    Param("NN_HIDDEN", "INT32", 16, 1, 256, "-", "Hidden neurons", reboot_required=True),
    Param("LOOP_RATE_HZ", "INT32", 250, 50, 1000, "Hz", "Control loop rate",
          long="Sub-loops run on integer dividers of it.", reboot_required=True),
    Param("SIM_WIND_MAX_SPD", "REAL32", 1.5, 0.0, 30.0, "m/s", "Wind max speed"),
    Param("FS_LINK_MS", "INT32", 500, 10, 10000, "ms", "Link loss timeout"),
)


@pytest.fixture
def ps():
    return ParamSet(DECLS)


def write(tmp_path, text, name="p.params"):
    path = tmp_path / name
    path.write_text(text)
    return path


# --- declarations --------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["ndo_k1", "NDOK1", "NDO-K1", "1NDO_K1", "NDO_K1 ", "_NDO_K1",
                                  "NDO_ABCDEFGHIJKLM"])  # last one is 17 characters
def test_bad_names_rejected(name):
    with pytest.raises(ValueError, match="name"):
        Param(name, "REAL32", 1.0, 0.0, 2.0, "-", "x")


def test_sixteen_character_name_accepted(ps):
    p = Param("SIM_ABCDEFGHIJKL", "INT32", 3, 0, 9, "-", "x")
    assert len(p.name) == 16
    ps = ParamSet(DECLS + (p,))
    ps.set(p.name, 4)
    assert ps.by_index(ps.index(p.name)) is p and ps[p.name] == 4


@pytest.mark.parametrize("kwargs, match", [
    (dict(default=3.0), "outside"),
    (dict(default=-0.5), "outside"),
    (dict(min=3.0, max=1.0), "above max"),
    (dict(default=math.nan), "finite"),
    (dict(max=math.inf), "finite"),
    (dict(ptype="INT32", default=1.5), "integer"),
    (dict(ptype="INT32", default=0, min=0, max=2 ** 24), "2\\*\\*24"),
    (dict(ptype="FLOAT"), "ptype"),
    (dict(unit=""), "unit"),
    (dict(short=""), "short"),
    (dict(group="NN"), "group prefix"),
])
def test_bad_declarations_rejected(kwargs, match):
    args = dict(name="NDO_K1", ptype="REAL32", default=1.0, min=0.0, max=2.0, unit="-", short="x")
    with pytest.raises(ValueError, match=match):
        Param(**(args | kwargs))


def test_group_defaults_to_name_prefix_and_types_are_normalised():
    p = Param("NDO_K2", "REAL32", 1, 0, 2, "-", "x")
    assert p.group == "NDO" and isinstance(p.default, float) and p.mav_type == MAV_REAL32
    q = Param("NN_SIZE", "INT32", 4.0, 1.0, 8.0, "-", "x")
    assert isinstance(q.default, int) and q.mav_type == MAV_INT32


def test_duplicate_declaration_rejected():
    with pytest.raises(ValueError, match="twice"):
        ParamSet(DECLS + (DECLS[0],))


# --- reading and writing -------------------------------------------------------------------

def test_starts_at_defaults_with_stable_indices(ps):
    assert ps.as_dict() == ps.defaults() == {p.name: p.default for p in DECLS}
    assert ps.names() == [p.name for p in DECLS]
    assert [ps.index(n) for n in ps.names()] == list(range(len(DECLS)))
    assert ps.by_index(3).name == "NN_HIDDEN" and ps.get("NN_HIDDEN") == 16
    with pytest.raises(IndexError):
        ps.by_index(len(DECLS))
    with pytest.raises(KeyError):
        ps["NDO_NOPE"]


def test_vector_reads_scalars_by_suffix(ps):
    assert ps.vector("NDO_LAM1", ("Z", "PHI")) == (0.1, 0.2)


@pytest.mark.parametrize("name, value, match", [
    ("NDO_NOPE", 1.0, "unknown"),
    ("NDO_K1", math.nan, "finite"),
    ("NDO_K1", math.inf, "finite"),
    ("NDO_K1", 100.5, "out of range"),
    ("NDO_K1", -1.0, "out of range"),
    ("NDO_K1", "2.0", "not a number"),
    ("NN_HIDDEN", 8.5, "not an integer"),
])
def test_rejected_write_changes_nothing(ps, name, value, match):
    before = ps.as_dict()
    with pytest.raises(ParamError, match=match):
        ps.set(name, value)
    assert ps.as_dict() == before and ps.version == 0


def test_reboot_required_refused_while_armed(ps):
    with pytest.raises(ParamError, match="armed"):
        ps.set("NN_HIDDEN", 32, armed=True)
    assert ps["NN_HIDDEN"] == 16
    assert ps.set("NN_HIDDEN", 16, armed=True) == 16  # re-writing the same value is harmless
    assert ps.set("NDO_K1", 3.0, armed=True) == 3.0  # ordinary gains change in flight
    assert ps.set("NN_HIDDEN", 32.0) == 32 and isinstance(ps["NN_HIDDEN"], int)


def test_version_counts_accepted_changes_only(ps):
    ps.set("NDO_K1", 3.0)
    assert ps.version == 1
    ps.set("NDO_K1", 3.0)  # no change
    with pytest.raises(ParamError):
        ps.set("NDO_K1", 1e6)
    assert ps.version == 1
    ps.update({"NDO_K1": 4.0, "NN_HIDDEN": 8})
    assert ps.version == 2


def test_update_is_all_or_nothing_and_reports_every_error(ps):
    with pytest.raises(ParamError) as e:
        ps.update({"NDO_K1": 5.0, "NDO_NOPE": 1.0, "NN_HIDDEN": 0, "NDO_LAM1_Z": math.nan})
    assert len(e.value.errors) == 3
    assert ps.as_dict() == ps.defaults() and ps.version == 0
    assert ps.update({"NDO_K1": 5.0, "NDO_LAM1_Z": 0.1}) == {"NDO_K1": 5.0}


def test_copy_is_independent_and_diff_lists_differences(ps):
    other = ps.copy()
    other.set("NDO_K1", 7.0)
    assert ps["NDO_K1"] == 2.0
    assert ps.diff(other) == {"NDO_K1": (2.0, 7.0)}
    assert ps.diff({"NN_HIDDEN": 16, "LOOP_RATE_HZ": 500}) == {"LOOP_RATE_HZ": (250, 500)}


# --- files ---------------------------------------------------------------------------------

def changed_set():
    ps = ParamSet(DECLS)
    ps.update({"NDO_K1": 0.1 + 0.2, "NDO_LAM1_Z": 1e-7, "NN_HIDDEN": 200,
               "SIM_WIND_MAX_SPD": 29.999999999999996})
    return ps


@pytest.mark.parametrize("save", ["save_qgc", "save_mavproxy", "save_mission_planner"])
def test_round_trip_is_exact(tmp_path, save):
    src = changed_set()
    path = tmp_path / "out.params"
    getattr(src, save)(path, header="generated by a test")
    dst = ParamSet(DECLS)
    dst.load(path)
    assert dst.as_dict() == src.as_dict()
    assert all(type(dst[n]) is type(src[n]) for n in src.names())
    assert "# generated by a test" in path.read_text()


def test_qgc_file_layout(tmp_path):
    path = tmp_path / "v.params"
    ParamSet(DECLS).save_qgc(path, sysid=1, compid=200)
    lines = path.read_text().splitlines()
    assert lines[0] == "# Onboard parameters for Vehicle 1"
    assert "# Vehicle-Id Component-Id Name Value Type" in lines
    assert "1\t200\tNDO_K1\t2.0\t9" in lines and "1\t200\tNN_HIDDEN\t16\t6" in lines


@pytest.mark.parametrize("text, fmt", [
    ("# Onboard parameters for Vehicle 1\n1\t1\tNDO_K1\t3.5\t9\n1\t1\tNN_HIDDEN\t8\t6\n", "qgc"),
    ("1 1 NDO_K1 3.5 9\n1 1 NN_HIDDEN 8 2\n", "qgc"),  # spaces, and an INT8 type code
    ("# mavproxy\nNDO_K1           3.500000\nNN_HIDDEN 8.000000  # comment\n", "mavproxy"),
    ("NDO_K1,3.5\r\nNN_HIDDEN , 8\r\n", "mission planner"),
])
def test_format_is_detected(tmp_path, text, fmt):
    ps = ParamSet(DECLS)
    assert ps.load_file(write(tmp_path, text)) == {"NDO_K1": 3.5, "NN_HIDDEN": 8}
    assert ps.as_dict() == ps.defaults()  # load_file parses without applying


def test_empty_and_comment_only_files_are_errors_that_change_nothing(tmp_path, ps):
    """A file with no parameter is a mistake (the wrong file, a truncated download), not a no-op."""
    for text in ("", "# only\n\n   # comments\n", "\ufeff"):
        with pytest.raises(ParamFileError, match=r"p\.params:1: no parameters in the file"):
            ps.load(write(tmp_path, text))
    assert ps.version == 0


def test_legal_value_far_from_default_loads(tmp_path, ps):
    ps.load(write(tmp_path, "NDO_K1 99.5\n"))
    assert ps["NDO_K1"] == 99.5


QGC_BAD = """# Onboard parameters for Vehicle 1
# Vehicle-Id Component-Id Name Value Type
1\t1\tNDO_K1\t3.0\t9
1\t1\tNDO_NOPE\t1.0\t9
1\t1\tNDO_LAM1_Z\t0.5
1\t1\tNDO_LAM1_PHI\tabc\t9
1\t1\tNN_HIDDEN\t32\t9
1\t1\tNDO_LAM1_PHI\t0.5\t6
1\t1\tLOOP_RATE_HZ\t5000\t6
1\t1\tSIM_WIND_MAX_SPD\tnan\t9
1\t1\tNDO_K1\t4.0\t9
1\t1\tFS_LINK_MS\t12.5\t6
"""


def test_every_qgc_error_reported_with_its_line_and_nothing_applied(tmp_path, ps):
    path = write(tmp_path, QGC_BAD)
    with pytest.raises(ParamFileError) as e:
        ps.load(path)
    got = dict(e.value.errors)
    assert sorted(got) == [4, 5, 6, 7, 8, 9, 10, 11, 12]
    expect = {4: "unknown", 5: "5 fields", 6: "not a number", 7: "wrong type", 8: "wrong type",
              9: "out of range", 10: "not finite", 11: "duplicate, first set on line 3",
              12: "not an integer"}
    for line, reason in expect.items():
        assert reason in got[line]
        assert f"{path}:{line}: " in str(e.value)
    assert ps.as_dict() == ps.defaults() and ps.version == 0


@pytest.mark.parametrize("text, line, reason", [
    ("NDO_K1 3.0\nNDO_K1 3.0 extra\n", 2, "MAVProxy"),
    ("NDO_K1 3.0\nNDO_K1 1_0\n", 2, "not a number"),
    ("NDO_K1,3.0\nNDO_LAM1_Z 0.5\n", 2, "Mission Planner"),
    ("NDO_K1,3.0\nNDO_LAM1_Z,0.5,1\n", 2, "Mission Planner"),
    ("1\t1\tNDO_K1\t3.0\t9\n1\t1\tNDO_LAM1_Z\t0.5\t42\n", 2, "MAV_PARAM_TYPE"),
    ("1\tx\tNDO_K1\t3.0\t9\n1\t1\tNDO_LAM1_Z\t0.5\t9\n", 1, "ids must be integers"),
])
def test_malformed_lines(tmp_path, ps, text, line, reason):
    with pytest.raises(ParamFileError) as e:
        ps.load(write(tmp_path, text))
    assert len(e.value.errors) == 1 and e.value.errors[0][0] == line
    assert reason in e.value.errors[0][1]
    assert ps.as_dict() == ps.defaults()


def test_file_while_armed_refuses_reboot_parameter_changes(tmp_path, ps):
    path = write(tmp_path, "NDO_K1 3.0\nNN_HIDDEN 32\n")
    with pytest.raises(ParamFileError) as e:
        ps.load(path, armed=True)
    assert e.value.errors[0][0] == 2 and "armed" in e.value.errors[0][1]
    assert ps["NDO_K1"] == 2.0
    assert ps.load(path) == {"NDO_K1": 3.0, "NN_HIDDEN": 32}


# --- docs and wire encoding ----------------------------------------------------------------

def test_markdown_has_every_name_and_a_section_per_group(ps):
    md = markdown_table(ps, title="Parameters")
    assert all(f"`{n}`" in md for n in ps.names())
    assert [line for line in md.splitlines() if line.startswith("## ")] == \
        ["## NDO", "## NN", "## LOOP", "## SIM", "## FS"]
    assert "| `LOOP_RATE_HZ` | INT32 | 250 | 50 .. 1000 | Hz |" in md
    assert "Cannot change while armed" in md and md.startswith("# Parameters\n")
    assert markdown_table(DECLS) == md.removeprefix("# Parameters\n\n")


def test_wire_encoding_float32_and_px4s_bytewise_int32(ps):
    """REAL32 as its float32; INT32 as PX4 sends it, the integer's bytes in the float field
    (PARAM_ENCODE_BYTEWISE), exact for every int32 but the signalling-NaN patterns (a float32 NaN
    read into a Python float comes back quiet), which no declared range comes near."""
    import struct
    assert ps.to_wire("NDO_LAM1_Z") == f32(0.1) != 0.1
    assert struct.pack("<f", ps.to_wire("NN_HIDDEN")) == struct.pack("<i", 16)
    assert ps.from_wire("NN_HIDDEN", int_to_wire(32)) == 32 and isinstance(ps.from_wire("NN_HIDDEN", 3.0), int)
    assert ps.from_wire("NN_HIDDEN", 32.0) == 1107296256  # a C-cast 32.0 is another number: out of range
    for n in (0, 1, 20, 2**23, 2**31 - 1, -1, -2**31, 2143289344):
        assert wire_to_int(int_to_wire(n)) == n
    assert all(0 <= p.min and p.max < 0x7F800001 for p in DECLARATIONS if p.ptype == "INT32")  # below the NaN patterns
    assert ps.from_wire("NDO_LAM1_Z", f32(0.1)) == 0.1  # echo of the current value: unchanged
    assert ps.from_wire("NDO_K1", f32(0.3)) == 0.3  # shortest decimal of the float32
    assert ps.from_wire("NDO_K1", f32(100.0)) == 100.0
    edge = ParamSet([Param("NDO_KX", "REAL32", 0.0, 0.0, 0.123456789012, "-", "x")])
    assert edge.set("NDO_KX", edge.from_wire("NDO_KX", f32(0.123456789012))) == 0.123456789012
    with pytest.raises(ParamError):
        ps.set("NN_HIDDEN", ps.from_wire("NN_HIDDEN", 2.5))  # the bytes of 2.5: 1075838976, out of range
