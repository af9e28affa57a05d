"""The site file: the documented example parses; every problem is reported with line and field."""

import re
from pathlib import Path

import numpy as np
import pytest

from db.calibration import Calibration
from db.sitefile import SiteError, parse_site
from db.store import import_site, latest_calibration, open_store
from tests.cli import topside

DOCS = Path(__file__).resolve().parents[1] / "docs" / "site.md"


def example_text() -> str:
    m = re.search(r"```toml\n(.*?)```", DOCS.read_text(), re.S)
    assert m, "docs/site.md has no ```toml example"
    return m.group(1)


def write_site(tmp_path: Path, text: str, calibrations=("cam1", "cam2", "deck")) -> Path:
    (tmp_path / "calib").mkdir(exist_ok=True)
    for cam in calibrations:
        Calibration(np.diag([1000.0, 1000.0, 1.0]), np.zeros(5), 1920, 1080, 0.3).save(
            tmp_path / "calib" / f"{cam}.json"
        )
    path = tmp_path / "site.toml"
    path.write_text(text)
    return path


def problems(path: Path) -> list[str]:
    with pytest.raises(SiteError) as info:
        parse_site(path)
    return [str(p) for p in info.value.problems]


def test_documented_example_is_valid(tmp_path):
    site = parse_site(write_site(tmp_path, example_text()))
    assert [c.name for c in site.cones] == ["A", "B", "C", "D"]
    assert site.pair("A2").topside_marker == 4
    assert site.camera("cam1").yaw_deg == -45.0
    assert site.camera("deck").pose.pitch_deg == 10.0
    assert site.cone("B").tolerance_m == 0.150


def line_of(text: str, needle: str, occurrence: int = 1) -> int:
    lines = [i for i, line in enumerate(text.splitlines(), 1) if needle in line]
    return lines[occurrence - 1]


def test_duplicate_marker_id_names_both_places(tmp_path):
    text = example_text().replace("jacket_marker = 3", "jacket_marker = 1")
    out = problems(write_site(tmp_path, text))
    first = line_of(text, "jacket_marker = 1", 1)
    second = line_of(text, "jacket_marker = 1", 2)
    assert out == [
        f"{tmp_path}/site.toml:{second}: pair[1].jacket_marker: marker id 1 used twice "
        f"(also pair[0].jacket_marker, line {first})"
    ]


def test_every_problem_is_listed_at_once(tmp_path):
    text = (
        example_text()
        .replace('cone = "A"\njacket_marker = 3', 'cone = "E"\njacket_marker = 3')
        .replace('calibration = "calib/cam2.json"\n', "")
        .replace("marker_size_m = 1.0   # side", "marker_size_m = 0.0   # side")
        .replace("h_m = 2.5\n\n# A marker", "hieght_m = 2.5\n\n# A marker")
    )
    out = problems(write_site(tmp_path, text))
    joined = "\n".join(out)
    assert "pair[1].cone: unknown cone 'E' (cones: A, B, C, D)" in joined
    assert "camera[1].calibration: camera 'cam2' has no calibration" in joined
    assert "pair[0].marker_size_m: must be > 0, got 0.0" in joined
    assert "pair[1].hieght_m: unknown field" in joined
    assert "pair[1].h_m: missing" in joined
    assert len(out) == 5
    for line in out:
        assert re.match(rf"{re.escape(str(tmp_path))}/site.toml:\d+: \S+: .+", line)
    assert f":{line_of(text, 'hieght_m')}: pair[1].hieght_m" in joined


def test_calibration_file_missing_and_unknown_pair(tmp_path):
    text = example_text().replace('pairs = ["A2"]', 'pairs = ["A3"]')
    out = problems(write_site(tmp_path, text, calibrations=("cam1", "deck")))
    assert any("camera[1].calibration: no file" in p and "cam2.json" in p for p in out)
    assert any("camera[1].pairs: unknown pair 'A3'" in p for p in out)


def test_toml_syntax_error_has_its_line(tmp_path):
    text = example_text().replace('name = "B"', 'name = "B')
    out = problems(write_site(tmp_path, text))
    assert len(out) == 1
    line = line_of(text, 'name = "B')
    assert out[0].startswith(f"{tmp_path}/site.toml:{line}: toml: syntax")


def test_wrong_types_and_unknown_dictionary(tmp_path):
    text = example_text().replace("h_m = 2.5", 'h_m = "2.5"', 1)
    text = text.replace("DICT_ARUCO_MIP_36h12", "DICT_NOPE")
    out = "\n".join(problems(write_site(tmp_path, text)))
    assert "pair[0].h_m: must be float, got '2.5'" in out
    assert "site.dictionary: unknown ArUco dictionary 'DICT_NOPE'" in out


def test_import_stores_site_and_calibrations(tmp_path):
    site = parse_site(write_site(tmp_path, example_text()))
    db = open_store(tmp_path / "t.sqlite")
    site_id = import_site(db, site)
    assert db["cones"].count_where("site_id = ?", [site_id]) == 4
    assert db["marker_pairs"].count_where("site_id = ?", [site_id]) == 2
    assert db["cameras"].count_where("site_id = ?", [site_id]) == 3
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    calib = latest_calibration(db, "cam1")
    assert (calib.width_px, calib.height_px) == (1920, 1080)


def test_cli_site_check_and_import(tmp_path):
    good = write_site(tmp_path, example_text())
    r = topside("site", "check", str(good))
    assert r.returncode == 0 and "OK" in r.stdout
    db = tmp_path / "env.sqlite"
    r = topside("site", "import", good, env={"TOPSIDE_DB": str(db)})
    assert r.returncode == 0, r.stderr
    assert db.exists()
    bad = tmp_path / "bad"
    bad.mkdir()
    path = write_site(bad, example_text().replace("jacket_marker = 3", "jacket_marker = 1"))
    r = topside("site", "import", str(path), "--db", str(tmp_path / "other.sqlite"))
    assert r.returncode == 1
    assert "marker id 1 used twice" in r.stderr and "nothing imported" in r.stderr


def test_any_damaged_site_file_gives_site_errors_not_crashes(tmp_path):
    """Property: whatever a line of the example is replaced with, parsing either succeeds or
    raises SiteError with file:line: field: message entries; never any other exception."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    lines = example_text().splitlines()
    path = write_site(tmp_path, example_text())
    values = st.one_of(
        st.text(max_size=30),
        st.integers().map(str),
        st.floats(allow_nan=True, allow_infinity=True).map(repr),
        st.sampled_from(
            ["[", "]]", "[[pair]]", "x = ", '"', "= 3", "[cone]", "id = 1", "{ }", "[{}]", "[1, 2]"]
        ),
        st.sampled_from(["{ a = 1 }", '["A1", 3]', "[[]]", "true", "1979-05-27", "-0.0", "1e999"]),
    )

    @settings(
        max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
    )
    @given(index=st.integers(0, len(lines) - 1), keep_key=st.booleans(), value=values)
    def check(index, keep_key, value):
        damaged = list(lines)
        key = damaged[index].split("=")[0] if "=" in damaged[index] else ""
        damaged[index] = f"{key}= {value}" if keep_key and key else value
        path.write_text("\n".join(damaged) + "\n")
        try:
            parse_site(path)
        except SiteError as exc:
            assert exc.problems
            for p in exc.problems:
                assert re.match(r".+:\d+: \S+: .+", str(p)), str(p)

    check()


def test_pose_problems_name_the_camera_and_line(tmp_path):
    text = example_text().replace("pitch_deg = 10.0", 'pitch_deg = "ten"')
    out = problems(write_site(tmp_path, text))
    line = line_of(text, 'pitch_deg = "ten"')
    assert out == [
        f"{tmp_path}/site.toml:{line}: camera[2].pose.pitch_deg: must be float, got 'ten'"
    ]


def test_dictionary_defaults_to_aruco_mip_36h12(tmp_path):
    text = example_text().replace('dictionary = "DICT_ARUCO_MIP_36h12"', "")
    assert parse_site(write_site(tmp_path, text)).dictionary == "DICT_ARUCO_MIP_36h12"


def test_a_malformed_calibration_file_is_a_site_problem(tmp_path):
    path = write_site(tmp_path, example_text())
    (tmp_path / "calib" / "cam2.json").write_text('{"K": "no"}')
    out = problems(path)
    assert len(out) == 1 and "camera[1].calibration" in out[0] and "cam2.json" in out[0]


BOARD = """
[[pair]]
id = "B1"
cone = "B"
jacket_marker = 40
topside_marker = 44
marker_size_m = 0.4
h_m = 2.5
board_rows = 2
board_cols = 2
board_gap_m = 0.1
"""


def test_a_board_pair_claims_all_its_ids_and_needs_room_between_markers(tmp_path):
    site = parse_site(write_site(tmp_path, example_text() + BOARD))
    assert site.pair("B1").jacket_ids == (40, 41, 42, 43)
    assert site.pair("B1").topside_ids == (44, 45, 46, 47)
    overlapping = example_text() + BOARD.replace("topside_marker = 44", "topside_marker = 43")
    out = problems(write_site(tmp_path, overlapping))
    assert any("pair[2].topside_marker: marker id 43 used twice" in p for p in out), out
    tight = example_text() + BOARD.replace("board_gap_m = 0.1", "board_gap_m = 0.05")
    (p,) = problems(write_site(tmp_path, tight))
    assert "pair[2].board_gap_m: 0.05 m is under two modules (0.100 m)" in p


def test_a_site_file_over_the_limit_is_refused_in_one_line_without_reading_it_all(tmp_path):
    """A valid site padded with comments past MAX_SITE_BYTES: one line saying so; /dev/zero
    (endless) is refused the same way, so the parser never holds more than the limit."""
    from db.sitefile import MAX_SITE_BYTES

    text = example_text()
    big = write_site(tmp_path, text + "#" * (MAX_SITE_BYTES - len(text.encode())) + "\n")
    assert big.stat().st_size == MAX_SITE_BYTES + 1
    for path in (big, Path("/dev/zero")):
        with pytest.raises(SiteError) as err:
            parse_site(path)
        (problem,) = err.value.problems
        assert (
            str(problem) == f"{path}:0: file: larger than {MAX_SITE_BYTES} bytes; not a site file"
        )
    r = topside("site", "check", str(big))
    assert r.returncode != 0 and r.stdout.strip().splitlines() == [
        f"{big}:0: file: larger than {MAX_SITE_BYTES} bytes; not a site file"
    ]


def toml_string(text: str) -> str:
    """text as a TOML basic string, every character that is not printable ASCII escaped."""
    out = []
    for ch in text:
        if " " <= ch <= "~" and ch not in '"\\':
            out.append(ch)
        else:
            out.append(f"\\u{ord(ch):04x}" if ord(ch) <= 0xFFFF else f"\\U{ord(ch):08x}")
    return '"' + "".join(out) + '"'


def test_any_nesting_is_refused_in_one_line_exactly_when_too_deep(tmp_path):
    """Property: a value nested d levels deep (arrays and inline tables mixed, strings and
    comments holding brackets of their own) is refused in one line naming its line when d is
    over MAX_NESTING, and otherwise reaches the fields' checks; never a RecursionError."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    from db.sitefile import MAX_NESTING

    path = write_site(tmp_path, example_text())
    deep = f"nested deeper than {MAX_NESTING} levels"

    @settings(
        max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
    )
    @given(
        openers=st.lists(st.sampled_from(["[", "{", "k.j"]), max_size=3 * MAX_NESTING),
        leaf=st.sampled_from(['"[[{{"', "'{{[['", '"""\n[[[\n"""', "1.5", "[]"]),
    )
    def check(openers, leaf):
        value, depth = leaf, 0 if leaf != "[]" else 1
        for o in reversed(openers):
            if o == "[":
                value, depth = f"[{value}, # [[[\n 1]", depth + 1
            elif o == "{":
                value, depth = f"{{ k = {value} }}", depth + 1
            else:
                value, depth = f"{{ a.b.c = {value} }}", depth + 1  # dotted: tables, not levels
        text = f"extra = {value}\n" + example_text()
        path.write_text(text)
        with pytest.raises(SiteError) as err:
            parse_site(path)
        out = [str(p) for p in err.value.problems]
        if depth > MAX_NESTING:
            line = line_of(text, "extra = ")
            assert len(out) == 1 and out[0].startswith(f"{path}:"), out
            assert deep in out[0] and int(out[0].split(":")[1]) >= line, out
        else:
            assert not any(deep in p for p in out), out
            assert any("extra: unknown table" in p for p in out), out

    check()


def test_any_camera_id_is_taken_only_when_it_can_name_a_file(tmp_path):
    """Property: a camera id of any characters is either refused on its line (path separators,
    NUL, controls, bidi overrides, too long) or taken as written."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    from db.site import BIDI_CONTROLS, MAX_ID_CHARS, id_problem

    path = write_site(tmp_path, example_text())
    tricky = st.sampled_from(["/", "\\", "\0", "\u202e", "\u2066", "\n", "\x7f", " ", ".", "é"])
    ids = st.lists(st.one_of(st.characters(codec="utf-8"), tricky), max_size=MAX_ID_CHARS + 3).map(
        "".join
    )

    @settings(
        max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
    )
    @given(name=ids)
    def check(name):
        text = example_text().replace('id = "cam1"', f"id = {toml_string(name)}")
        path.write_text(text)
        try:
            site = parse_site(path)
        except SiteError as exc:
            assert id_problem(name) is not None or name in ("cam2", "deck"), name
            assert any(p.field == "camera[0].id" for p in exc.problems)
            for p in exc.problems:
                assert "\n" not in str(p) and not set(str(p)) & BIDI_CONTROLS
            return
        assert id_problem(name) is None
        assert site.cameras[0].id == name
        assert "/" not in name and "\0" not in name and len(name) <= MAX_ID_CHARS

    check()


def test_a_radio_cameras_datagrams_and_link_rate_are_read_and_checked(tmp_path):
    """datagrams (a boolean) and link_kbps (1 to 10^7) on a camera: read, written back the
    same, and refused with the field's name when of the wrong kind or out of range."""
    from dataclasses import replace

    from db.sitefile import site_to_toml

    radio = 'id = "cam1"\ndatagrams = true\nlink_kbps = 2000\n'
    site = parse_site(write_site(tmp_path, example_text().replace('id = "cam1"\n', radio, 1)))
    cam1 = site.camera("cam1")
    assert cam1.datagrams is True and cam1.link_kbps == 2000.0
    assert [c.datagrams for c in site.cameras if c.id != "cam1"] == [False] * (
        len(site.cameras) - 1
    )
    again = parse_site(write_site(tmp_path, site_to_toml(site)))
    assert replace(again, path=site.path) == site
    bad = 'id = "cam1"\ndatagrams = "yes"\nlink_kbps = 0\n'
    out = "\n".join(problems(write_site(tmp_path, example_text().replace('id = "cam1"\n', bad, 1))))
    assert "camera[0].datagrams: must be bool, got 'yes'" in out
    assert "camera[0].link_kbps: a link of 0 kbit/s: give 1 to 10000000" in out
