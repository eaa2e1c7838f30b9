"""The scripted bad-input suite of issue 10: every bad input a clear error, nothing destroyed, no silent
wrong answer, no good input refused.

Each case is generated at test time from the shipped samples (tests/data/campaign_small.csv, the ipa-ur10
series B excerpt, the built-in URDFs, a table built into a tmp folder), run through the real CLI entry
(`collector.cli.main`, in-process, stdout/stderr captured at the file-descriptor level so C++ parser
output counts too) and classified:

- traceback: stderr contains "Traceback";      - hang: the case took longer than HANG_S;
- multi-line: stderr of a refused input is not exactly one `localcal: error: …` line (or a numpy/Python
  warning leaked);                             - wrong exit code: a refusal that is not exit 2;
- silent wrong result: a bad input accepted (exit 0);  - good input refused: a good input not exit 0;
- input destroyed / output destroyed: any file of the case folder changed, appeared or vanished (a
  pre-existing -o file counts as output) except the output of an accepted good input.

Each case asserts its own row, and test_summary (last) prints the table and asserts every row is zero.
Cases of the table loader (calib/table.py, the correctors engineer's) carry the id prefix `table-`.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from calib.dh import FLANGE_FRAME
from calib.kinematics import MODEL_DIR
from calib.synthetic import default_holders_mm
from collector.cli import main
from collector.data import IPA_UR10
from collector.formats import output_paths

DATA = Path(__file__).parent / "data"
CAMPAIGN = DATA / "campaign_small.csv"
SERIES_B = IPA_UR10 / "series_B_joint_configurations.csv"
HANG_S = 10.0
ROWS = (
    "traceback",
    "hang",
    "multi-line error",
    "wrong exit code",
    "silent wrong result",
    "good input refused",
    "input destroyed",
    "output destroyed",
)
SUMMARY: dict[str, dict[str, bool]] = {}


# ---- sample files, generated -------------------------------------------------------------------------
def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines()


def campaign_cell(d: Path, row: int, col: str, value: str, name: str = "c.csv") -> Path:
    """The shipped campaign with one cell replaced (row 0 = first data row)."""
    lines = _lines(CAMPAIGN)
    header = lines[0].split(",")
    cells = lines[1 + row].split(",")
    cells[header.index(col)] = value
    lines[1 + row] = ",".join(cells)
    (d / name).write_text("\n".join(lines) + "\n")
    return d / name


def series_b(d: Path, edit: Callable[[list[list[str]]], None] | None = None, name: str = "b.csv") -> Path:
    """Series B (';' and decimal commas) with an edit of its cells (rows[0] = header)."""
    rows = [ln.split(";") for ln in _lines(SERIES_B)]
    if edit:
        edit(rows)
    (d / name).write_text("\n".join(";".join(r) for r in rows) + "\n")
    return d / name


def b_cell(col: str, value: str, row: int = 1) -> Callable[[list[list[str]]], None]:
    def edit(rows: list[list[str]]) -> None:
        rows[row][rows[0].index(col)] = value

    return edit


def drop_std(rows: list[list[str]]) -> None:
    keep = [i for i, c in enumerate(rows[0]) if "_std_" not in c]
    rows[:] = [[r[i] for i in keep] for r in rows]


def collinear_campaign(d: Path, name: str = "c.csv", row: int = 5, coincide: bool = False) -> Path:
    """One triplet with SMR 3 on the line SMR 1 - SMR 2 (or on SMR 1)."""
    lines = _lines(CAMPAIGN)
    header = lines[0].split(",")
    cells = lines[1 + row].split(",")
    for a in "xyz":
        p1, p2 = (float(cells[header.index(f"smr{i}_{a}_mm")]) for i in (1, 2))
        cells[header.index(f"smr3_{a}_mm")] = f"{p1 if coincide else (p1 + p2) / 2:.6f}"
    lines[1 + row] = ",".join(cells)
    (d / name).write_text("\n".join(lines) + "\n")
    return d / name


def write(d: Path, name: str, text: str) -> Path:
    (d / name).write_text(text)
    return d / name


def nested(depth: int) -> str:
    return "[" * depth + "]" * depth


def mapping_toml(d: Path, **override: str) -> Path:
    """The ipa-ur10 preset with top-level / section keys overridden by raw TOML values."""
    text = (Path(__file__).parent.parent / "collector" / "formats" / "presets" / "ipa-ur10.toml").read_text()
    out = []
    section = ""
    for ln in text.splitlines():
        if ln.startswith("["):
            section = ln.strip("[] ")
        key = ln.split("=")[0].strip()
        full = f"{section}.{key}" if section else key
        if "=" in ln and full in override:
            ln = f"{key} = {override.pop(full)}"
        out.append(ln)
    for full, value in override.items():  # keys the preset does not have
        section, _, key = full.rpartition(".")
        out.append(f"[{section}]\n{key} = {value}" if section else f"{key} = {value}")
    return write(d, "m.toml", "\n".join(out) + "\n")


def plate_json(d: Path, scale: float = 1.0, **extra: object) -> Path:
    doc = {"holders_mm": (default_holders_mm() * scale).tolist(), **extra}
    return write(d, "plate.json", json.dumps(doc))


def urdf(d: Path, replace: tuple[str, str] | None = None, text: str | None = None) -> Path:
    xml = (MODEL_DIR / "ur10.urdf").read_text() if text is None else text
    if replace:
        xml = xml.replace(*replace)
    return write(d, "robot.urdf", xml)


def table_edit(
    d: Path, base: Path, edit: Callable[[dict], None] | None = None, raw: str | None = None
) -> Path:
    doc = json.loads((base / "table.json").read_text())
    if edit:
        edit(doc)
    return write(d, "t.json", raw if raw is not None else json.dumps(doc))


def canonical(d: Path, base: Path, edit: Callable[[list[list[str]]], None]) -> Path:
    rows = [ln.split(",") for ln in _lines(base / "b6.csv")]
    edit(rows)
    return write(d, "k.csv", "\n".join(",".join(r) for r in rows) + "\n")


def add_column(name: str, value: str) -> Callable[[list[list[str]]], None]:
    def edit(rows: list[list[str]]) -> None:
        rows[0].append(name)
        for r in rows[1:]:
            r.append(value)

    return edit


POSES = "x_mm,y_mm,z_mm,rx_deg,ry_deg,rz_deg\n1782.5953,-22.6429,579.5691,-101.0889,-36.6854,102.7138\n"


# ---- cases --------------------------------------------------------------------------------------------
@dataclass
class Case:
    """argv from (case folder, base folder); good: must succeed; out: the -o it may write when good;
    message: a fragment the refusal must contain; owner 'table' = the table loader's case."""

    id: str
    argv: Callable[[Path, Path], list[str]]
    good: bool = False
    message: str = ""
    preexisting_out: bool = True


C, B = str(CAMPAIGN), str(SERIES_B)
UR = ["--robot", "ur10"]


def _o(d: Path) -> str:
    return str(d / "out.csv")


def _t(d: Path) -> str:
    return str(d / "out.json")


CASES: list[Case] = [
    # -- hangs and tracebacks
    Case(
        "smr-1e308-import",
        lambda d, b: ["import", str(campaign_cell(d, 3, "smr2_y_mm", "1e308")), "-o", _o(d)],
        message="c.csv:5: column smr2_y_mm: '1e308' is outside the plausible range",
    ),
    Case(
        "smr-1e308-build",
        lambda d, b: ["build", str(campaign_cell(d, 3, "smr2_y_mm", "1e308")), *UR, "-o", _t(d)],
        message="plausible range",
    ),
    Case(
        "smr-1e308-eval",
        lambda d, b: ["eval", str(campaign_cell(d, 3, "smr2_y_mm", "1e308")), *UR],
        message="plausible range",
    ),
    Case(
        "smr-1e15-says-range-not-collinear",
        lambda d, b: ["import", str(campaign_cell(d, 0, "smr1_x_mm", "1e15")), "-o", _o(d)],
        message="smr1_x_mm: '1e15' is outside",
    ),
    Case(
        "csv-field-over-131072",
        lambda d, b: ["import", str(campaign_cell(d, 2, "q1_deg", "1" * 140_000)), "-o", _o(d)],
        message="c.csv:",
    ),
    Case(
        "poses-json-nested",
        lambda d, b: ["correct", str(b / "table.json"), str(write(d, "p.json", nested(100_000))), "--no-ik"],
        message="p.json: nested too deeply",
    ),
    Case(
        "plate-json-nested",
        lambda d, b: ["import", C, "--plate", str(write(d, "plate.json", nested(100_000))), "-o", _o(d)],
        message="plate.json: nested too deeply",
    ),
    Case(
        "plate-toml-nested",
        lambda d, b: [
            "import",
            C,
            "--plate",
            str(write(d, "plate.toml", "holders_mm = " + nested(5000))),
            "-o",
            _o(d),
        ],
        message="plate.toml",
    ),
    Case(
        "mapping-convention-int",
        lambda d, b: [
            "import",
            B,
            "--mapping",
            str(mapping_toml(d, **{"rotation.convention": "5"})),
            "-o",
            _o(d),
        ],
        message="[rotation] convention must be a non-empty string",
    ),
    Case(
        "mapping-separator-int",
        lambda d, b: ["import", B, "--mapping", str(mapping_toml(d, separator="5")), "-o", _o(d)],
        message="separator must be a non-empty string",
    ),
    Case(
        "mapping-std-position-int",
        lambda d, b: ["import", B, "--mapping", str(mapping_toml(d, **{"std.position": "5"})), "-o", _o(d)],
        message="[std] position must be a list of 3 column names",
    ),
    Case(
        "mapping-model-int",
        lambda d, b: ["import", B, "--mapping", str(mapping_toml(d, model="10")), "-o", _o(d)],
        message="model must be a non-empty string",
    ),
    Case(
        "mapping-unit-list",
        lambda d, b: [
            "import",
            B,
            "--mapping",
            str(mapping_toml(d, **{"joints.unit": '["rad"]'})),
            "-o",
            _o(d),
        ],
        message="[joints] unit",
    ),
    Case(
        "mapping-decimal-bool",
        lambda d, b: ["import", B, "--mapping", str(mapping_toml(d, decimal="true")), "-o", _o(d)],
        message="decimal must be a non-empty string",
    ),
    Case(
        "mapping-groups-target-int",
        lambda d, b: ["import", B, "--mapping", str(mapping_toml(d, **{"groups.target": "3"})), "-o", _o(d)],
        message="[groups] target",
    ),
    Case(
        "mapping-columns-bools",
        lambda d, b: [
            "import",
            B,
            "--mapping",
            str(mapping_toml(d, **{"position.columns": "[true, false, true]"})),
            "-o",
            _o(d),
        ],
        message="[position] columns",
    ),
    # -- data destroyed
    Case(
        "import-collinear-keeps-old-output",
        lambda d, b: ["import", str(collinear_campaign(d)), "-o", _o(d)],
        message="c.csv:7: SMR triplet unusable: the three centres are (nearly) collinear",
    ),
    Case(
        "build-collinear-refused",
        lambda d, b: ["build", str(collinear_campaign(d)), *UR, "-o", _t(d)],
        message="collinear",
    ),
    Case(
        "eval-collinear-refused", lambda d, b: ["eval", str(collinear_campaign(d)), *UR], message="collinear"
    ),
    Case(
        "import-coincident-smrs",
        lambda d, b: ["import", str(collinear_campaign(d, row=1, coincide=True)), "-o", _o(d)],
        message="c.csv:3: SMR triplet unusable: SMRs 1-3",
    ),
    Case(
        "build-o-is-data",
        lambda d, b: ["build", str(shutil.copy(CAMPAIGN, d / "c.csv")), *UR, "-o", str(d / "c.csv")],
        message="is also an input",
    ),
    Case(
        "build-o-is-data-other-spelling",
        lambda d, b: ["build", str(shutil.copy(CAMPAIGN, d / "c.csv")), *UR, "-o", str(d / "." / "c.csv")],
        message="is also an input",
    ),
    Case(
        "build-o-hardlink-of-data",
        lambda d, b: [
            "build",
            str(shutil.copy(CAMPAIGN, d / "c.csv")),
            *UR,
            "-o",
            str(_link(d / "c.csv", d / "alias.csv")),
        ],
        message="is also an input",
    ),
    Case(
        "import-o-is-input",
        lambda d, b: ["import", str(shutil.copy(CAMPAIGN, d / "c.csv")), "-o", str(d / "c.csv")],
        message="is also an input",
    ),
    Case(
        "import-o-is-plate",
        lambda d, b: ["import", C, "--plate", str(plate_json(d)), "-o", str(d / "plate.json")],
        message="is also an input",
    ),
    Case(
        "correct-o-is-table",
        lambda d, b: [
            "correct",
            str(shutil.copy(b / "table.json", d / "t.json")),
            str(write(d, "p.csv", POSES)),
            "--no-ik",
            "-o",
            str(d / "t.json"),
        ],
        message="is also an input",
    ),
    Case(
        "correct-o-is-poses",
        lambda d, b: [
            "correct",
            str(b / "table.json"),
            str(write(d, "p.csv", POSES)),
            "--no-ik",
            "-o",
            str(d / "p.csv"),
        ],
        message="is also an input",
    ),
    Case(
        "o-fifo",
        lambda d, b: ["import", C, "-o", str(_fifo(d / "fifo.csv"))],
        message="is a FIFO",
        preexisting_out=False,
    ),
    Case(
        "o-dev-null",
        lambda d, b: ["import", C, "-o", "/dev/null"],
        message="/dev/null: is a character device",
        preexisting_out=False,
    ),
    Case(
        "o-symlink",
        lambda d, b: ["import", C, "-o", str(_symlink(d))],
        message="is a symbolic link",
        preexisting_out=False,
    ),
    Case(
        "o-read-only",
        lambda d, b: ["import", C, "-o", str(_read_only(d / "ro.csv"))],
        message="is read-only",
        preexisting_out=False,
    ),
    Case(
        "o-folder",
        lambda d, b: ["build", C, *UR, "-o", str(_mkdir(d / "sub"))],
        message="is a folder",
        preexisting_out=False,
    ),
    Case(
        "o-missing-folder",
        lambda d, b: ["import", C, "-o", str(d / "nope" / "x.csv")],
        message="does not exist",
        preexisting_out=False,
    ),
    # -- silent wrong results
    Case(
        "campaign-underscore-number",
        lambda d, b: ["import", str(campaign_cell(d, 0, "q2_deg", "4_5.1")), "-o", _o(d)],
        message="'4_5.1' is not a number",
    ),
    Case(
        "campaign-arabic-digits",
        lambda d, b: ["import", str(campaign_cell(d, 0, "q2_deg", "\u0661\u0662")), "-o", _o(d)],
        message="is not a number",
    ),
    Case(
        "mapping-underscore-number",
        lambda d, b: [
            "import",
            str(series_b(d, b_cell("measurement_x", "38_3,7"))),
            "--preset",
            "ipa-ur10",
            "-o",
            _o(d),
        ],
        message="b.csv:2: column measurement_x: '38_3,7' is not a number",
    ),
    Case(
        "poses-json-bool",
        lambda d, b: [
            "correct",
            str(b / "table.json"),
            str(write(d, "p.json", json.dumps([[1782.6, -22.6, 579.6, True, False, 102.7]]))),
            "--no-ik",
        ],
        message="p.json: pose 0",
    ),
    Case(
        "poses-json-string",
        lambda d, b: [
            "correct",
            str(b / "table.json"),
            str(write(d, "p.json", json.dumps([["1782.6", -22.6, 579.6, 0, 0, 0]]))),
            "--no-ik",
        ],
        message="p.json: pose 0",
    ),
    Case(
        "poses-json-nan",
        lambda d, b: [
            "correct",
            str(b / "table.json"),
            str(write(d, "p.json", "[[NaN, 0, 0, 0, 0, 0]]")),
            "--no-ik",
        ],
        message="p.json",
    ),
    Case(
        "plate-json-bool",
        lambda d, b: [
            "import",
            C,
            "--plate",
            str(write(d, "plate.json", json.dumps({"holders_mm": [[True, 0, 0], [60, 0, 0], [0, 50, 0]]}))),
            "-o",
            _o(d),
        ],
        message="plate.json: holders_mm",
    ),
    Case(
        "canonical-6dof-unknown-column",
        lambda d, b: ["import", str(canonical(d, b, add_column("q0_deg", "1"))), "-o", _o(d)],
        message="unexpected columns q0_deg",
    ),
    Case(
        "canonical-6dof-extra-note-column",
        lambda d, b: ["import", str(canonical(d, b, add_column("note", "x"))), "-o", _o(d)],
        message="unexpected columns note",
    ),
    Case(
        "plate-8x-too-small",
        lambda d, b: ["build", C, *UR, "--plate", str(plate_json(d, 1 / 8)), "-o", _t(d)],
        message="plate.json: the nominal holders do not fit",
    ),
    Case(
        "plate-8x-too-small-import",
        lambda d, b: ["import", C, "--plate", str(plate_json(d, 1 / 8)), "-o", _o(d)],
        message="do not fit",
    ),
    Case(
        "plate-tool-nan",
        lambda d, b: [
            "import",
            C,
            "--plate",
            str(
                write(
                    d,
                    "plate.json",
                    json.dumps({"holders_mm": default_holders_mm().tolist()})[:-1]
                    + ', "tool_mm": [NaN, 0, 0]}',
                )
            ),
            "-o",
            _o(d),
        ],
        message="plate.json",
    ),
    Case(
        "plate-tool-1e308",
        lambda d, b: ["import", C, "--plate", str(plate_json(d, tool_mm=[1e308, 0, 0])), "-o", _o(d)],
        message="plate.json: tool_mm",
    ),
    Case(
        "plate-collinear-holders",
        lambda d, b: [
            "import",
            C,
            "--plate",
            str(write(d, "plate.json", json.dumps({"holders_mm": [[0, 0, 0], [60, 0, 0], [120, 0, 0]]}))),
            "-o",
            _o(d),
        ],
        message="collinear",
    ),
    Case("tool-mm-nan", lambda d, b: ["import", C, "--tool-mm", "nan,0,0", "-o", _o(d)], message="--tool-mm"),
    Case(
        "tool-mm-underscore",
        lambda d, b: ["import", C, "--tool-mm", "1_0,0,0", "-o", _o(d)],
        message="--tool-mm",
    ),
    Case(
        "tool-mm-1e308",
        lambda d, b: ["import", C, "--tool-mm", "1e308,0,0", "-o", _o(d)],
        message="plausible range",
    ),
    Case(
        "euler-1e308",
        lambda d, b: [
            "import",
            str(series_b(d, b_cell("measurement_rx", "1e308"))),
            "--preset",
            "ipa-ur10",
            "-o",
            _o(d),
        ],
        message="column measurement_rx: '1e308' is outside",
    ),
    Case(
        "series-b-position-1e308-eval",
        lambda d, b: [
            "eval",
            str(series_b(d, b_cell("measurement_y", "1e308"))),
            "--preset",
            "ipa-ur10",
            *UR,
        ],
        message="plausible range",
    ),
    Case(
        "series-b-joint-1e5-rad",
        lambda d, b: [
            "import",
            str(series_b(d, b_cell("elbow_joint", "1e5"))),
            "--preset",
            "ipa-ur10",
            "-o",
            _o(d),
        ],
        message="elbow_joint",
    ),
    Case(
        "poses-position-1e308",
        lambda d, b: [
            "correct",
            str(b / "table.json"),
            str(write(d, "p.csv", "x_mm,y_mm,z_mm,rx_deg,ry_deg,rz_deg\n1e308,0,0,0,0,0\n")),
            "--no-ik",
        ],
        message="p.csv:2: column x_mm: '1e308' is outside the plausible range",
    ),
    Case(
        "poses-angle-1e308",
        lambda d, b: [
            "correct",
            str(b / "table.json"),
            str(write(d, "p.csv", "x_mm,y_mm,z_mm,rx_deg,ry_deg,rz_deg\n1000,0,0,1e308,0,0\n")),
            "--no-ik",
        ],
        message="rx_deg",
    ),
    Case(
        "campaign-joint-1e308",
        lambda d, b: ["build", str(campaign_cell(d, 7, "q4_deg", "1e308")), *UR, "-o", _t(d)],
        message="q4_deg",
    ),
    Case(
        "campaign-target-1e30",
        lambda d, b: ["import", str(campaign_cell(d, 0, "target", "1e30")), "-o", _o(d)],
        message="column target: '1e30' is not an integer",
    ),
    # -- good input refused
    Case(
        "good-series-b-without-std",
        lambda d, b: ["import", str(series_b(d, drop_std)), "--preset", "ipa-ur10", "-o", _o(d)],
        good=True,
    ),
    Case(
        "series-b-half-std-columns",
        lambda d, b: [
            "import",
            str(series_b(d, lambda r: _drop_col(r, "measurement_std_x"))),
            "--preset",
            "ipa-ur10",
            "-o",
            _o(d),
        ],
        message="measurement_std_x",
    ),
    Case(
        "good-urdf-continuous",
        lambda d, b: [
            "build",
            C,
            "--urdf",
            str(urdf(d, ('type="revolute"', 'type="continuous"'))),
            "--flange",
            FLANGE_FRAME,
            "-o",
            _t(d),
        ],
        good=True,
    ),
    Case(
        "good-campaign-semicolon",
        lambda d, b: [
            "import",
            str(write(d, "s.csv", CAMPAIGN.read_text().replace(",", ";"))),
            "--separator",
            ";",
            "-o",
            _o(d),
        ],
        good=True,
    ),
    Case(
        "good-campaign-semicolon-decimal-comma",
        lambda d, b: [
            "build",
            str(write(d, "s.csv", CAMPAIGN.read_text().replace(",", ";").replace(".", ","))),
            "--separator",
            ";",
            "--decimal",
            ",",
            *UR,
            "-o",
            _t(d),
        ],
        good=True,
    ),
    Case(
        "campaign-semicolon-says-separator",
        lambda d, b: ["import", str(write(d, "s.csv", CAMPAIGN.read_text().replace(",", ";"))), "-o", _o(d)],
        message="--separator ';'",
    ),
    Case(
        "separator-with-preset",
        lambda d, b: ["import", B, "--preset", "ipa-ur10", "--separator", ";", "-o", _o(d)],
        message="--separator and --decimal",
    ),
    Case(
        "separator-two-chars",
        lambda d, b: ["import", C, "--separator", ";;", "-o", _o(d)],
        message="separator ';;'",
    ),
    Case(
        "decimal-equals-separator",
        lambda d, b: ["import", C, "--decimal", ",", "-o", _o(d)],
        message="separator ','",
    ),
    Case(
        "good-plate-true-holders",
        lambda d, b: ["import", C, "--plate", str(plate_json(d)), "-o", _o(d)],
        good=True,
    ),
    Case("good-hardlink-unrelated-output", lambda d, b: ["import", C, "-o", _o(d)], good=True),
    Case("good-import-series-b", lambda d, b: ["import", B, "--preset", "ipa-ur10", "-o", _o(d)], good=True),
    Case("good-eval-campaign", lambda d, b: ["eval", C, *UR, "--json"], good=True),
    Case("good-eval-table-with-data", lambda d, b: ["eval", str(b / "table.json"), "--data", C], good=True),
    Case(
        "good-correct-with-ik",
        lambda d, b: ["correct", str(b / "table.json"), str(write(d, "p.csv", POSES)), "-o", _o(d)],
        good=True,
    ),
    Case(
        "good-correct-json-poses",
        lambda d, b: [
            "correct",
            str(b / "table.json"),
            str(
                write(
                    d, "p.json", json.dumps([[1782.5953, -22.6429, 579.5691, -101.0889, -36.6854, 102.7138]])
                )
            ),
            "-o",
            _t(d),
        ],
        good=True,
    ),
    # -- unclear messages
    Case(
        "urdf-parse-error-one-line",
        lambda d, b: [
            "build",
            C,
            "--urdf",
            str(urdf(d, text="<robot><joint></robot>")),
            "--flange",
            FLANGE_FRAME,
            "-o",
            _t(d),
        ],
        message="cannot parse URDF",
    ),
    Case(
        "urdf-missing-limits",
        lambda d, b: [
            "build",
            C,
            "--urdf",
            str(urdf(d, ("<limit ", "<nolimit "))),
            "--flange",
            FLANGE_FRAME,
            "-o",
            _t(d),
        ],
        message="cannot parse URDF",
    ),
    Case(
        "urdf-binary",
        lambda d, b: [
            "build",
            C,
            "--urdf",
            str(_binary(d / "robot.urdf")),
            "--flange",
            FLANGE_FRAME,
            "-o",
            _t(d),
        ],
        message="robot.urdf",
    ),
    Case(
        "robot-name-is-a-file",
        lambda d, b: ["build", C, "--robot", str(CAMPAIGN), "-o", _t(d)],
        message="unknown robot model",
    ),
    Case(
        "input-dev-null",
        lambda d, b: ["import", "/dev/null", "-o", _o(d)],
        message="/dev/null: is a character",
    ),
    Case("input-fifo", lambda d, b: ["import", str(_fifo(d / "in.csv")), "-o", _o(d)], message="is a FIFO"),
    Case("input-missing", lambda d, b: ["import", str(d / "none.csv"), "-o", _o(d)], message="no such file"),
    Case(
        "input-binary",
        lambda d, b: ["import", str(_binary(d / "bin.csv")), "-o", _o(d)],
        message="not a text",
    ),
    Case(
        "input-empty", lambda d, b: ["import", str(write(d, "e.csv", "")), "-o", _o(d)], message="empty file"
    ),
    Case(
        "input-header-only",
        lambda d, b: ["import", str(write(d, "h.csv", _lines(CAMPAIGN)[0] + "\n")), "-o", _o(d)],
        message="no data rows",
    ),
    Case(
        "campaign-ragged-row",
        lambda d, b: ["build", str(campaign_cell(d, 4, "q1_deg", "1,2")), *UR, "-o", _t(d)],
        message="expected 17 fields",
    ),
    Case(
        "campaign-inf-cell",
        lambda d, b: ["eval", str(campaign_cell(d, 4, "q1_deg", "inf")), *UR],
        message="is not a finite number",
    ),
    Case(
        "campaign-duplicate-pose",
        lambda d, b: ["import", str(campaign_cell(d, 1, "fiducial", "0")), "-o", _o(d)],
        message="duplicate",
    ),
    Case(
        "eval-single-target-campaign",
        lambda d, b: ["eval", str(write(d, "one.csv", "\n".join(_lines(CAMPAIGN)[:3]) + "\n")), *UR],
        message="",
    ),
    Case(
        "poses-csv-unknown-column",
        lambda d, b: [
            "correct",
            str(b / "table.json"),
            str(
                write(d, "p.csv", POSES.replace("rz_deg", "rz_deg,q0_deg").replace("102.7138", "102.7138,5"))
            ),
            "--no-ik",
        ],
        message="joint columns must be q1_deg..qN_deg without gaps, got q0_deg",
    ),
    Case(
        "poses-csv-unknown-column-beside-joints",
        lambda d, b: [
            "correct",
            str(b / "table.json"),
            str(write(d, "p.csv",
                      POSES.replace("rz_deg", "rz_deg,q1_deg,speed").replace("102.7138", "102.7138,5,1"))),
            "--no-ik",
        ],
        message="unexpected columns speed",
    ),
    Case(
        "option-neighbours-2",
        lambda d, b: ["eval", B, "--preset", "ipa-ur10", "--neighbours", "2"],
        message="--neighbours",
    ),
    Case(
        "option-format-bogus",
        lambda d, b: ["import", C, "--format", "xyz", "-o", _o(d)],
        message="unknown format",
    ),
    Case(
        "option-robot-bogus",
        lambda d, b: ["eval", C, "--robot", "ur99"],
        message="unknown robot model 'ur99'",
    ),
    Case("option-unknown", lambda d, b: ["eval", C, "--bogus"], message="No such option"),
    Case(
        "preset-unknown",
        lambda d, b: ["import", B, "--preset", "nope", "-o", _o(d)],
        message="unknown preset",
    ),
    # -- the table loader's cases (calib/table.py)
    Case("table-nested", lambda d, b: ["eval", str(write(d, "t.json", nested(100_000)))], message="t.json"),
    Case(
        "table-target-2e64",
        lambda d, b: ["eval", str(table_edit(d, b, lambda t: t["entries"][0].update(target=2**70)))],
        message="target",
    ),
    Case(
        "table-n-poses-2e64",
        lambda d, b: [
            "eval",
            str(table_edit(d, b, lambda t: t["entries"][0]["quality"].update(n_poses=2**70))),
        ],
        message="n_poses",
    ),
    Case(
        "table-target-1e30",
        lambda d, b: ["eval", str(table_edit(d, b, lambda t: t["entries"][0].update(target=1e30)))],
        message="target",
    ),
    Case(
        "table-global-quality-empty",
        lambda d, b: ["eval", str(table_edit(d, b, lambda t: t["global"].update(quality={})))],
        message="quality",
    ),
    Case(
        "table-global-quality-string",
        lambda d, b: ["eval", str(table_edit(d, b, lambda t: t["global"].update(quality="good")))],
        message="quality",
    ),
    Case(
        "table-entries-empty",
        lambda d, b: ["eval", str(table_edit(d, b, lambda t: t.update(entries=[])))],
        message="entries",
    ),
    Case(
        "table-bool-as-number",
        lambda d, b: [
            "eval",
            str(table_edit(d, b, lambda t: t["entries"][0]["X"].update(t_mm=[True, 0, 0]))),
        ],
        message="t_mm",
    ),
    Case(
        "table-robot-name-path",
        lambda d, b: [
            "correct",
            str(table_edit(d, b, lambda t: t["robot"].update(name=str(CAMPAIGN)))),
            str(write(d, "p.csv", POSES)),
            "--no-ik",
        ],
        message="",
    ),
    Case(
        "table-flange-changed",
        lambda d, b: [
            "correct",
            str(table_edit(d, b, lambda t: t["robot"].update(flange="tool0"))),
            str(write(d, "p.csv", POSES)),
            "--no-ik",
        ],
        message="flange",
    ),
    Case(
        "table-joint-names-changed",
        lambda d, b: [
            "correct",
            str(table_edit(d, b, lambda t: t["robot"].update(joint_names=["a", "b", "c", "d", "e", "f"]))),
            str(write(d, "p.csv", POSES)),
            "--no-ik",
        ],
        message="joint",
    ),
    Case(
        "table-sha-changed",
        lambda d, b: [
            "correct",
            str(table_edit(d, b, lambda t: t["robot"].update(urdf_sha256="0" * 64))),
            str(write(d, "p.csv", POSES)),
            "--no-ik",
        ],
        message="",
    ),
    Case(
        "table-t-1e308",
        lambda d, b: [
            "correct",
            str(table_edit(d, b, lambda t: t["entries"][0]["Y"].update(t_mm=[1e308, 0, 0]))),
            str(write(d, "p.csv", POSES)),
            "--no-ik",
        ],
        message="t_mm",
    ),
    Case(
        "table-truncated",
        lambda d, b: ["eval", str(table_edit(d, b, raw=(b / "table.json").read_text()[:500]))],
        message="t.json",
    ),
]


def _drop_col(rows: list[list[str]], name: str) -> None:
    i = rows[0].index(name)
    for r in rows:
        del r[i]


def _link(src: Path, dst: Path) -> Path:
    os.link(src, dst)
    return dst


def _fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


def _symlink(d: Path) -> Path:
    (d / "real.csv").write_text("previous result\n")
    (d / "link.csv").symlink_to(d / "real.csv")
    return d / "link.csv"


def _read_only(path: Path) -> Path:
    path.write_text("previous result\n")
    path.chmod(0o444)
    return path


def _mkdir(path: Path) -> Path:
    path.mkdir()
    return path


def _binary(path: Path) -> Path:
    path.write_bytes(bytes(range(256)) * 4)
    return path


# ---- the runner -----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A table built from the shipped campaign and the canonical 6-DOF form of series B."""
    from calib import table as tbl
    from calib.kinematics import RobotModel
    from collector.formats import measurements, sixdof
    from collector.services import offline

    d = tmp_path_factory.mktemp("bad_inputs_base")
    tbl.save(offline.build(measurements.read_poses(CAMPAIGN), RobotModel.load("ur10")), d / "table.json")
    sixdof.write_6dof_csv(measurements.read_poses(SERIES_B, preset="ipa-ur10"), d / "b6.csv")
    return d


def snapshot(d: Path) -> dict[str, tuple]:
    """Every node under d: its type and (for files) content hash and mode; FIFOs are never opened."""
    out = {}
    for p in sorted(d.rglob("*")):
        st = p.lstat()
        if stat.S_ISREG(st.st_mode):
            out[str(p)] = ("file", hashlib.sha256(p.read_bytes()).hexdigest(), st.st_mode)
        elif stat.S_ISLNK(st.st_mode):
            out[str(p)] = ("link", os.readlink(p))
        else:
            out[str(p)] = ("node", stat.S_IFMT(st.st_mode), st.st_ino)
    return out


def outputs_of(argv: list[str]) -> set[str]:
    return {argv[i + 1] for i, a in enumerate(argv[:-1]) if a in ("-o", "--out")}


def classify(
    case: Case, code: int, err: str, seconds: float, before: dict, after: dict, outputs: set[str]
) -> dict[str, bool]:
    changed = {p for p in before.keys() | after.keys() if before.get(p) != after.get(p)}
    allowed = outputs if case.good and code == 0 else set()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    warned = any("Warning" in ln and not ln.startswith("localcal: warning:") for ln in lines)
    return {
        "traceback": "Traceback" in err,
        "hang": seconds > HANG_S,
        "multi-line error": (
            not case.good and code != 0 and (len(lines) != 1 or not lines[0].startswith("localcal: error: "))
        )
        or warned,
        "wrong exit code": not case.good and code not in (0, 2),
        "silent wrong result": not case.good and code == 0,
        "good input refused": case.good and code != 0,
        "input destroyed": bool(changed - outputs - allowed),
        "output destroyed": bool((changed & outputs) - allowed),
    }


def run_main(argv: list[str]) -> tuple[int, str]:
    """main() as the console script runs it: the exit code, and the traceback of an exception that
    escaped it (which the console script would print)."""
    try:
        main(argv)
    except SystemExit as exc:
        return (exc.code if isinstance(exc.code, int) else 0 if exc.code is None else 1), ""
    except pytest.fail.Exception:  # pytest-timeout's hang report
        raise
    except BaseException as exc:  # noqa: BLE001 - a bug: reported as the traceback it would print
        import traceback

        return 1, "".join(traceback.format_exception(exc))
    return 0, ""


@pytest.mark.timeout(60)
@pytest.mark.parametrize("case", [pytest.param(c, id=c.id) for c in CASES])
def test_bad_input(case: Case, base: Path, tmp_path: Path, capfd: pytest.CaptureFixture) -> None:
    d = tmp_path / "case"
    d.mkdir()
    argv = case.argv(d, base)
    outputs = outputs_of(argv)
    for out in outputs:
        if out == "/dev/null":  # never let a regression replace the real device: the check must refuse it
            with pytest.raises(output_paths.OutputError):
                output_paths.check_output_path(out)
        elif case.preexisting_out and not Path(out).exists() and Path(out).parent.is_dir():
            Path(out).write_text("a previous good result\n")
    before = snapshot(d)
    capfd.readouterr()
    t0 = time.perf_counter()
    code, escaped = run_main(argv)
    seconds = time.perf_counter() - t0
    cap = capfd.readouterr()
    err = cap.err + escaped
    after = snapshot(d)
    if "/dev/null" in outputs:
        assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
    rows = classify(case, code, err, seconds, before, after, outputs)
    SUMMARY[case.id] = rows
    bad = [r for r, v in rows.items() if v]
    assert not bad, f"{case.id}: {bad}; exit {code}; stderr: {err.strip()[:600]}"
    if not case.good and case.message:
        assert case.message in cap.err, cap.err
    if case.good:
        for out in outputs:
            assert Path(out).stat().st_size > 100


def test_summary() -> None:
    """The closing table: how many cases ended in each failure class; every row must be 0 (the
    table-loader cases are also counted in their own column)."""
    if len(SUMMARY) < len(CASES) // 2:
        pytest.skip("run with the whole module to get the summary")
    table = {k: v for k, v in SUMMARY.items() if k.startswith("table-")}
    lines = [
        f"{len(SUMMARY)} bad/good inputs scripted ({len(table)} of the table loader)",
        f"{'row':<22}{'count':>6}{'of which table-':>17}",
    ]
    for row in ROWS:
        n = sum(v[row] for v in SUMMARY.values())
        nt = sum(v[row] for v in table.values())
        lines.append(f"{row:<22}{n:>6}{nt:>17}")
    clean = sum(not any(v.values()) for v in SUMMARY.values())
    lines.append(f"{'clean':<22}{clean:>6}")
    print("\n" + "\n".join(lines))
    for row in ROWS:
        assert sum(v[row] for v in SUMMARY.values()) == 0, "\n".join(lines)


def test_continuous_joints_are_unlimited_revolute_joints() -> None:
    """The good-urdf-continuous case above is accepted; here: it is the same arm, without limits."""
    import numpy as np

    from calib.kinematics import RobotModel

    xml = (MODEL_DIR / "ur10.urdf").read_text()
    revolute = RobotModel.from_urdf_string(xml, FLANGE_FRAME)
    unlimited = xml.replace('type="revolute"', 'type="continuous"')
    continuous = RobotModel.from_urdf_string(unlimited, FLANGE_FRAME)
    q = np.random.default_rng(0).uniform(-3, 3, (20, 6))
    np.testing.assert_allclose(continuous.fk(q), revolute.fk(q), atol=1e-9)
    assert np.all(np.isinf(continuous.upper_rad)) and np.all(np.isfinite(revolute.upper_rad))
    np.testing.assert_array_equal(continuous.velocity_rad_s, revolute.velocity_rad_s)
