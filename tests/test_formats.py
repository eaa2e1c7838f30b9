"""One input layer (collector/formats/): the same bad number is refused the same way by every command.

Every command option that takes numbers, and every command that reads a plate file, gets the same bad
values (digit separators, non-ASCII digits, booleans, nan, an overflow to inf, nothing; collinear or
too few holders) through the real CLI entry; each must be one `localcal: error:` line naming the option
(or the file), exit 2, stdout empty and the case folder unchanged (nothing written, nothing lost).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from helpers import run

from collector.campaign import planning, session
from collector.errors import UserError, one_line
from collector.formats import numbers, plate, vectors

DATA = Path(__file__).parent / "data"
CAMPAIGN = DATA / "campaign_small.csv"

# Python's float()/int() take '1_0' (= 10) and non-ASCII digits; numpy takes 'true' (= 1.0), and 'nan',
# '1e309' (= inf) are floats: every command sees these (the parser's own test adds more)
BAD = {"underscore": "1_0", "arabic-indic": "١٢", "bool": "true", "nan": "nan", "overflow": "1e309",
       "empty": ""}
MORE_BAD = ("１２", "-inf", "Infinity", "0x10", "1,5", "1.2.3", "e3", "+", "٫5")
GOOD = ("12", "-1.5", "+.5", "2e-3", "1E3", "0.", "007")

# (id, argv with {d} = the case folder and {v} = the bad cell, the option named in the message)
VECTOR_OPTIONS = [
    ("plan --tracker-pose", ["plan", "{d}/targets.csv", "--robot", "ur10", "--dry-run",
                             "--tracker-pose", "{v},0,1000,0,0,0"], "--tracker-pose"),
    ("plan --tracker-pose rotation", ["plan", "{d}/targets.csv", "--robot", "ur10", "--dry-run",
                                      "--tracker-pose", "2000,0,1000,0,{v},0"], "--tracker-pose"),
    ("plan --start-deg", ["plan", "{d}/targets.csv", "--robot", "ur10", "--dry-run",
                          "--start-deg", "0,-90,{v},-90,0,0"], "--start-deg"),
    ("correct --seed-deg", ["correct", "{d}/table.json", "{d}/poses.csv", "--seed-deg", "{v},-90,0,-90,0,0",
                            "-o", "{d}/out.csv"], "--seed-deg"),
    ("import --tool-mm", ["import", "{d}/c.csv", "--tool-mm", "0,{v},0", "-o", "{d}/out.csv"], "--tool-mm"),
    ("build --tool-mm", ["build", "{d}/c.csv", "--robot", "ur10", "--tool-mm", "{v},0,0",
                         "-o", "{d}/t.json"], "--tool-mm"),
    ("eval --tool-mm", ["eval", "{d}/c.csv", "--robot", "ur10", "--tool-mm", "0,0,{v}"], "--tool-mm"),
    ("report --tool-mm", ["report", "{d}/c.csv", "--robot", "ur10", "-o", "{d}/rep", "--tool-mm", "{v},0,0"],
     "--tool-mm"),
    ("report --beta-targets", ["report", "{d}/c.csv", "--robot", "ur10", "-o", "{d}/rep",
                               "--beta-targets", "3,{v}"], "--beta-targets"),
    ("validate plan --cube-centre", ["validate", "plan", "-o", "{d}/val", "--table", "{d}/table.json",
                                     "--cube-size-mm", "200", "--cube-centre", "{v},0,800"], "--cube-centre"),
    ("validate plan --orientation", ["validate", "plan", "-o", "{d}/val", "--table", "{d}/table.json",
                                     "--cube-size-mm", "200", "--orientation", "0,{v},0"], "--orientation"),
    ("validate plan --tracker-pose", ["validate", "plan", "-o", "{d}/val", "--table", "{d}/table.json",
                                      "--cube-size-mm", "200", "--tracker-pose", "2000,0,{v},0,0,0"],
     "--tracker-pose"),
    ("simulate --targets", ["simulate", "--targets", "0,{v}"], "--targets"),
    ("simulate --offset-deg", ["simulate", "--offset-deg", "0.02,{v},0,0,0,0,0"], "--offset-deg"),
    ("study domain --spreads-deg", ["study", "domain", "--spreads-deg", "{v},2"], "--spreads-deg"),
    ("study domain --fiducials", ["study", "domain", "--fiducials", "8,{v}"], "--fiducials"),
]

HOLDERS = [[0.0, 0.0, 0.0], [50.0, 0.0, 0.0], [0.0, 50.0, 0.0]]
BAD_PLATES = {  # file name → content
    "true.json": '{"holders_mm": [[true, 0, 0], [50, 0, 0], [0, 50, 0]]}',
    "string.json": '{"holders_mm": [["12", 0, 0], [50, 0, 0], [0, 50, 0]]}',
    "nan.toml": "holders_mm = [[nan, 0, 0], [50, 0, 0], [0, 50, 0]]\n",
    "overflow.json": '{"holders_mm": [[1e309, 0, 0], [50, 0, 0], [0, 50, 0]]}',
    "arabic.json": '{"holders_mm": [[١٢, 0, 0], [50, 0, 0], [0, 50, 0]]}',
    "empty.json": "",
    "collinear.json": '{"holders_mm": [[0, 0, 0], [50, 0, 0], [100, 0, 0]]}',
    "two.json": '{"holders_mm": [[0, 0, 0], [50, 0, 0]]}',
    "facing-zero.json": '{"holders_mm": [[0, 0, 0], [50, 0, 0], [0, 50, 0]], "smr_facing": [0, 0, 0]}',
}
PLATE_COMMANDS = [
    ("import --plate", ["import", "{d}/c.csv", "--plate", "{p}", "-o", "{d}/out.csv"]),
    ("build --plate", ["build", "{d}/c.csv", "--robot", "ur10", "--plate", "{p}", "-o", "{d}/t.json"]),
    ("eval --plate", ["eval", "{d}/c.csv", "--robot", "ur10", "--plate", "{p}"]),
    ("report --plate", ["report", "{d}/c.csv", "--robot", "ur10", "-o", "{d}/rep", "--plate", "{p}"]),
    ("plan --plate", ["plan", "{d}/targets.csv", "--robot", "ur10", "--dry-run", "--plate", "{p}"]),
    ("run --plate", ["run", "{d}/session", "--robot", "fake", "--tracker", "fake", "--plate", "{p}"]),
]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The inputs every case copies: the shipped campaign, its targets as a targets CSV, a table built
    from it and three of its poses as a world-pose file."""
    from calib import table as tbl
    from calib.kinematics import RobotModel
    from collector.formats import measurements, world_poses
    from collector.services import offline

    d = tmp_path_factory.mktemp("formats_inputs")
    poses = measurements.read_poses(CAMPAIGN)
    shutil.copy(CAMPAIGN, d / "c.csv")
    tbl.save(offline.build(poses, RobotModel.load("ur10")), d / "table.json")
    world_poses.write_world_poses(poses.S[:3], d / "poses.csv")
    rows = [ln.split(",") for ln in CAMPAIGN.read_text().splitlines()]
    targets = [",".join([r[0], *r[2:8]]) for r in rows[1:] if r[1] == "0"]
    (d / "targets.csv").write_text("target," + ",".join(rows[0][2:8]) + "\n" + "\n".join(targets) + "\n")
    return d


def snapshot(d: Path) -> dict[str, str]:
    """Every path under d and its content hash (folders: '')."""
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else ""
            for p in sorted(d.rglob("*"))}


def refused(argv: list[str], d: Path, capsys: pytest.CaptureFixture) -> str:
    """Run argv in case folder d; assert exit 2, one error line, no stdout, d unchanged; the line."""
    before = snapshot(d)
    code, out, err = run(argv, capsys)
    lines = err.strip().splitlines()
    assert code == 2 and out == "", (argv, code, out, err)
    assert len(lines) == 1 and lines[0].startswith("localcal: error: "), (argv, err)
    assert snapshot(d) == before, argv
    return lines[0]


def case_folder(tmp_path: Path, inputs: Path) -> Path:
    shutil.copytree(inputs, tmp_path / "case")
    return tmp_path / "case"


@pytest.mark.parametrize("bad", list(BAD.values()), ids=list(BAD))
@pytest.mark.parametrize(("argv", "option"), [c[1:] for c in VECTOR_OPTIONS],
                         ids=[c[0] for c in VECTOR_OPTIONS])
def test_every_number_option_refuses_the_same_bad_values(
    tmp_path: Path, inputs: Path, capsys: pytest.CaptureFixture, argv: list[str], option: str, bad: str
) -> None:
    d = case_folder(tmp_path, inputs)
    cmd = [a.replace("{d}", str(d)).replace("{v}", bad) for a in argv]
    line = refused(cmd, d, capsys)
    value = cmd[cmd.index(option) + 1]
    assert f"{option} {value!r}" in line, line


@pytest.mark.parametrize("name", list(BAD_PLATES))
@pytest.mark.parametrize("argv", [c[1] for c in PLATE_COMMANDS], ids=[c[0] for c in PLATE_COMMANDS])
def test_every_plate_option_refuses_the_same_bad_plates(
    tmp_path: Path, inputs: Path, capsys: pytest.CaptureFixture, argv: list[str], name: str
) -> None:
    d = case_folder(tmp_path, inputs)
    (d / name).write_text(BAD_PLATES[name])
    line = refused([a.replace("{d}", str(d)).replace("{p}", str(d / name)) for a in argv], d, capsys)
    with pytest.raises(UserError) as exc:  # the one reader's refusal, word for word
        plate.read_holders(d / name)
    assert line == f"localcal: error: {one_line(exc.value)}" and line.startswith(f"localcal: error: {name}")
    if name == "collinear.json":
        assert line.endswith("holders_mm: the three centres are (nearly) collinear (height 0 mm over a "
                             "100 mm side)"), line


def test_the_number_parser_takes_plain_decimals_only() -> None:
    """The one parser behind every reader: the good forms parse as float() would, the bad ones not."""
    for text in GOOD:
        assert numbers.number_problem(text) == "" and numbers.parse_float(text, "x") == float(text)
    for text in (*BAD.values(), *MORE_BAD):
        assert numbers.number_problem(text), text
        with pytest.raises(UserError, match=r"^here: "):
            numbers.parse_float(text, "here")
    assert numbers.number_problem("1e309") == "is not a finite number (beyond a 64-bit float)"
    assert numbers.parse_int("-1", "x") == -1
    for text in ("1_0", "١٢", "1.0", "true", "", f"{2**31}"):
        with pytest.raises(UserError, match="is not an integer"):
            numbers.parse_int(text, "x")


def test_cli_vectors_take_good_values_and_say_count_and_unit() -> None:
    assert vectors.parse_vector(" 1, -2.5,3e2 ", 3, "--tool-mm", "x,y,z mm").tolist() == [1.0, -2.5, 300.0]
    assert vectors.parse_vector("1,2,4", None, "--spreads-deg", "deg", positive=True).tolist() == [1, 2, 4]
    assert vectors.parse_ints("0, 5,48", "--targets") == [0, 5, 48]
    with pytest.raises(UserError, match=r"^--tool-mm '1,2': expected three numbers separated by ',' "
                                        r"\(x,y,z mm; plain decimals\)$"):
        vectors.parse_vector("1,2", 3, "--tool-mm", "x,y,z mm")
    with pytest.raises(UserError, match=r"^--tool-mm '1e6,0,0': outside the plausible range ±100000 mm$"):
        vectors.parse_vector("1e6,0,0", 3, "--tool-mm", "x,y,z mm", numbers.POS_LIMIT)
    with pytest.raises(UserError, match="positive"):
        vectors.parse_vector("1,0", None, "--spreads-deg", "deg", positive=True)
    with pytest.raises(UserError, match=">= 1"):
        vectors.parse_ints("8,0", "--fiducials", minimum=1)


def test_plate_reader_gives_every_command_the_same_holders(tmp_path: Path) -> None:
    """JSON and TOML, holders with and without smr_facing: one reader; load_plate (import/build/eval)
    and read_holders (plan/run) agree on the holders."""
    (tmp_path / "p.json").write_text(json.dumps({"holders_mm": HOLDERS, "smr_facing": [0, 0, 2]}))
    (tmp_path / "p.toml").write_text(f"holders_mm = {HOLDERS}\n")
    a, b = plate.read_holders(tmp_path / "p.json"), plate.read_holders(tmp_path / "p.toml")
    assert np.array_equal(a.holders_mm, HOLDERS) and np.array_equal(b.holders_mm, HOLDERS)
    assert a.smr_facing.tolist() == [0, 0, 2] and b.smr_facing is None
    assert session.plate_file_holders(tmp_path / "p.toml") == HOLDERS  # run --plate
    h, facing = planning.read_plate_holders(tmp_path / "p.json")  # plan --plate
    assert np.array_equal(h, HOLDERS) and facing.tolist() == [0, 0, 2]
    g = plate.load_plate(tmp_path / "p.json")  # import | build | eval | report --plate
    d = np.linalg.norm(np.diff(g.points_mm[[0, 1, 2, 0]], axis=0), axis=1)
    assert np.allclose(d, np.linalg.norm(np.diff(np.array(HOLDERS)[[0, 1, 2, 0]], axis=0), axis=1))


def test_good_values_pass_the_same_commands(tmp_path: Path, inputs: Path, capsys: pytest.CaptureFixture
                                            ) -> None:
    """The refusals above are the parser's, not the command's: good values plan (dry run)."""
    d = case_folder(tmp_path, inputs)
    (d / "plate.json").write_text(json.dumps({"holders_mm": HOLDERS}))
    code, out, err = run(["plan", str(d / "targets.csv"), "--robot", "ur10", "--dry-run", "--force",
                          "--tracker-pose", "2500,0,1000,0,0,180", "--start-deg", "0,-90,0,-90,0,0",
                          "--plate", str(d / "plate.json")], capsys)
    assert code == 0, err
