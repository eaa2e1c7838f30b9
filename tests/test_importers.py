"""Importers: good files give the right PoseSet; every bad file gives one line naming file:line and column."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib import se3
from calib.dataset import NO_TARGET, PoseSet
from collector.data import IPA_UR10
from collector.errors import UserError
from collector.formats import campaign_csv, measurements, plate, sixdof, world_poses

DATA = Path(__file__).parent / "data"
SERIES_B = IPA_UR10 / "series_B_joint_configurations.csv"
CAMPAIGN = DATA / "campaign_small.csv"


def _poses(n: int = 6, J: int = 12, seed: int = 1, smr: bool = True) -> PoseSet:
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, (J, n))
    S = se3.from_rotvec(rng.normal(0, 1, (J, 3)), rng.uniform(-2000, 2000, (J, 3)))
    holders = np.array([[45.0, 0.0, 40.0], [-25.0, 40.0, 40.0], [-20.0, -45.0, 40.0]])
    P = se3.apply(S[:, None], holders[None]) if smr else None
    target = np.repeat(np.arange(J // 3), 3)
    fiducial = np.tile(np.arange(3), J // 3)
    return PoseSet(q, S, target, fiducial, P)


# ---- canonical and mapped 6-DOF -----------------------------------------------------------------
def test_canonical_6dof_round_trip(tmp_path: Path) -> None:
    poses = _poses(smr=False)
    out = tmp_path / "six.csv"
    sixdof.write_6dof_csv(poses, out)
    back = measurements.read_poses(out)
    assert back.meta["format"] == "6dof"
    np.testing.assert_allclose(back.q_rad, poses.q_rad, atol=1e-10)
    np.testing.assert_allclose(back.S, poses.S, atol=1e-6)
    np.testing.assert_array_equal(back.target, poses.target)
    np.testing.assert_array_equal(back.fiducial, poses.fiducial)


def test_ipa_preset_reads_series_b_like_scipy() -> None:
    poses = measurements.read_poses(SERIES_B, preset="ipa-ur10")
    assert len(poses) == 1495 and poses.q_rad.shape == (1495, 6)
    assert not poses.has_targets and poses.meta["model"] == "ur10"
    # row 2 of the file (first data row), decoded by hand from its decimal-comma cells
    np.testing.assert_allclose(poses.q_rad[0], [-3.14159, -1.5708, 0, -1.5708, 0, 0])
    np.testing.assert_allclose(poses.S[0, :3, 3], [383.76294, -3240.8734, 201.93157])
    R = Rotation.from_euler("XYZ", [-90.179302, -20.118749, -90.169308], degrees=True).as_matrix()
    np.testing.assert_allclose(poses.S[0, :3, :3], R, atol=1e-12)
    assert poses.meta["position_std_mm"].shape == (1495, 3)
    np.testing.assert_allclose(poses.meta["position_std_mm"][0], [0.031674, 0.013252, 0.0037622])


def test_mapping_with_groups_and_units(tmp_path: Path) -> None:
    mapping = tmp_path / "m.toml"
    mapping.write_text(
        'separator = "\\t"\n[joints]\ncolumns = ["a", "b"]\nunit = "deg"\n'
        '[position]\ncolumns = ["px", "py", "pz"]\nunit = "m"\n'
        '[rotation]\ncolumns = ["r1", "r2", "r3"]\nunit = "rad"\nconvention = "zyx"\n'
        '[groups]\ntarget = "tgt"\nfiducial = "fid"\n'
    )
    data = tmp_path / "d.tsv"
    data.write_text("tgt\tfid\ta\tb\tpx\tpy\tpz\tr1\tr2\tr3\n0\t0\t90\t-45\t1\t2\t3\t0.1\t0.2\t0.3\n"
                    "0\t1\t10\t20\t0.5\t0\t0\t0\t0\t0\n")
    poses = measurements.read_poses(data, fmt="6dof", mapping=mapping)
    np.testing.assert_allclose(poses.q_rad[0], np.radians([90, -45]))
    np.testing.assert_allclose(poses.S[0, :3, 3], [1000, 2000, 3000])
    np.testing.assert_allclose(poses.S[0, :3, :3], Rotation.from_euler("zyx", [0.1, 0.2, 0.3]).as_matrix())
    assert list(poses.target) == [0, 0] and list(poses.fiducial) == [0, 1]


@pytest.mark.parametrize(
    ("toml", "message"),
    [
        ('[joints]\ncolumns = ["a"]\n[position]\ncolumns = ["x", "y"]\n[rotation]\ncolumns = ["a","b","c"]\n',
         "[position] columns must be a list of 3"),
        ('[joints]\ncolumns = ["a"]\nunit = "grad"\n[position]\ncolumns = ["x","y","z"]\n'
         '[rotation]\ncolumns = ["a","b","c"]\n', "unit 'grad' is not one of rad, deg"),
        ('[joints]\ncolumns = ["a"]\n[position]\ncolumns = ["x","y","z"]\n'
         '[rotation]\ncolumns = ["a","b","c"]\nconvention = "XYQ"\n', "convention 'XYQ'"),
        ('colour = 1\n[joints]\ncolumns = ["a"]\n', "unknown key(s) colour"),
        ('[joints]\ncolumns = ["a"\n', "not valid TOML"),
    ],
)
def test_bad_mapping_files(tmp_path: Path, toml: str, message: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(toml)
    with pytest.raises(UserError, match=None) as err:
        sixdof.load_mapping(path)
    assert message in str(err.value) and "bad.toml" in str(err.value)


def test_unknown_preset_lists_known_ones() -> None:
    with pytest.raises(UserError, match="unknown preset 'nope'.*ipa-ur10"):
        sixdof.load_mapping("nope")


# ---- campaign CSV: bad files --------------------------------------------------------------------
GOOD_HEADER = ",".join(campaign_csv.campaign_header(6))
ROW = "0,{f},10,20,30,40,50,60," + ",".join(str(v) for v in range(1, 10))


def _write(tmp_path: Path, lines: list[str], name: str = "campaign.csv") -> Path:
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize(
    ("lines", "message"),
    [
        ([GOOD_HEADER, ROW.format(f=0), ROW.format(f=1).replace(",30,", ",abc,", 1)],
         "campaign.csv:3: column q3_deg: 'abc' is not a number"),
        ([GOOD_HEADER, ROW.format(f=0).replace(",40,", ",nan,", 1)],
         "campaign.csv:2: column q4_deg: 'nan' is not a finite number"),
        ([GOOD_HEADER, ROW.format(f=0), ROW.format(f=0)],
         "campaign.csv:3: duplicate (target 0, fiducial 0), first on line 2"),
        ([GOOD_HEADER.replace("smr2_y_mm", "smr2_yy_mm"), ROW.format(f=0)],
         "campaign.csv:1: not a campaign CSV header: missing columns smr2_y_mm; "
         "unexpected columns smr2_yy_mm"),
        ([GOOD_HEADER, ROW.format(f=0) + ",7"], "campaign.csv:2: expected 17 fields"),
        ([GOOD_HEADER, ROW.format(f=0).replace("0,0,", "0,1.5,", 1)],
         "campaign.csv:2: column fiducial: '1.5' is not an integer"),
        ([GOOD_HEADER, ROW.format(f=1)], "target 0 has no fiducial 0"),
        ([GOOD_HEADER], "campaign.csv: header but no data rows"),
        ([""], "campaign.csv: empty file"),
        (["# only a comment"], "campaign.csv: empty file"),
    ],
)
def test_bad_campaign_files(tmp_path: Path, lines: list[str], message: str) -> None:
    path = _write(tmp_path, lines)
    with pytest.raises(UserError) as err:
        campaign_csv.read_campaign_csv(path)
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_joint_count_must_match_model(tmp_path: Path) -> None:
    path = _write(tmp_path, [GOOD_HEADER, ROW.format(f=0)])
    with pytest.raises(UserError, match="has 6 joint columns .* robot model has 7 joints"):
        campaign_csv.read_campaign_csv(path, n_joints=7)
    with pytest.raises(UserError, match="robot model has 7 joints"):
        measurements.read_poses(SERIES_B, preset="ipa-ur10", n_joints=7)


def test_bad_6dof_cells_name_line_and_column(tmp_path: Path) -> None:
    lines = SERIES_B.read_text().splitlines()[:5]
    cells = lines[3].split(";")
    cells[16] = "1,2,3"  # measurement_y: decimal comma twice
    lines[3] = ";".join(cells)
    path = _write(tmp_path, lines, "b.csv")
    with pytest.raises(UserError, match=r"b\.csv:4: column measurement_y: '1,2,3' is not a number"):
        measurements.read_poses(path, preset="ipa-ur10")
    with pytest.raises(UserError, match="missing columns measurement_rz"):
        _write(tmp_path, [lines[0].replace("measurement_rz;", "rz;"), lines[1]], "c.csv")
        measurements.read_poses(tmp_path / "c.csv", preset="ipa-ur10")


def test_unknown_header_says_what_to_do(tmp_path: Path) -> None:
    path = _write(tmp_path, ["a,b,c", "1,2,3"], "x.csv")
    with pytest.raises(UserError, match="--format 6dof with --preset or --mapping"):
        measurements.read_poses(path)


# ---- poses to correct ---------------------------------------------------------------------------
def test_world_poses_csv_and_json_agree(tmp_path: Path) -> None:
    T = se3.from_rotvec(np.radians([[10.0, -20, 30], [0, 0, 1]]), [[1.0, 2, 3], [-4, 5, 6]])
    world_poses.write_world_poses(T, tmp_path / "p.csv")
    rows = [dict(zip(sixdof.POSE_COLUMNS, [1, 2, 3, 10, -20, 30], strict=True)), [-4, 5, 6, 0, 0, 1]]
    (tmp_path / "p.json").write_text(__import__("json").dumps(rows))
    np.testing.assert_allclose(world_poses.read_world_poses(tmp_path / "p.csv"), T, atol=1e-9)
    np.testing.assert_allclose(world_poses.read_world_poses(tmp_path / "p.json"), T, atol=1e-12)
    (tmp_path / "bad.json").write_text('[{"x_mm": 1}]')
    with pytest.raises(UserError, match="bad.json: pose 0: needs x_mm"):
        world_poses.read_world_poses(tmp_path / "bad.json")


# ---- campaign CSV: good file (needs calib.triplet) -----------------------------------------------
def test_campaign_round_trip_recovers_poses(tmp_path: Path) -> None:
    poses = _poses()
    out = tmp_path / "c.csv"
    campaign_csv.write_campaign_csv(poses, out)
    back = measurements.read_poses(out)
    assert back.meta["format"] == "campaign"
    np.testing.assert_allclose(back.smr_mm, poses.smr_mm, atol=1e-6)
    np.testing.assert_allclose(back.q_rad, poses.q_rad, atol=1e-10)
    # the mean-shape frame differs from the holders' frame by one fixed transform: S_i S_j^-1 agrees
    rel_true = poses.S[1:] @ se3.inv(poses.S[:1])
    rel_back = back.S[1:] @ se3.inv(back.S[:1])
    np.testing.assert_allclose(rel_back, rel_true, atol=1e-4)  # SMRs written to 1e-6 mm
    assert back.target_ids.tolist() == [0, 1, 2, 3] and NO_TARGET not in back.target


def test_group_ids_are_checked(tmp_path: Path) -> None:
    path = _write(tmp_path, [GOOD_HEADER, ROW.format(f=0).replace("0,0,", "-2,0,", 1)])
    with pytest.raises(UserError, match=r"campaign.csv:2: column target: -2 is below -1"):
        campaign_csv.read_campaign_csv(path)
    path = _write(tmp_path, [GOOD_HEADER, ROW.format(f=0).replace("0,0,", "0,-1,", 1)])
    with pytest.raises(UserError, match=r"campaign.csv:2: column fiducial: -1 is negative"):
        campaign_csv.read_campaign_csv(path)


def test_bom_crlf_and_trailing_blank_lines_read_like_the_clean_file(tmp_path: Path) -> None:
    """What spreadsheet programs and Windows editors write is the same data."""
    clean = measurements.read_poses(CAMPAIGN)
    text = CAMPAIGN.read_text()
    dirty = tmp_path / "dirty.csv"
    dirty.write_bytes(b"\xef\xbb\xbf" + text.replace("\n", "\r\n").encode() + b"\r\n\r\n\n")
    poses = measurements.read_poses(dirty)
    np.testing.assert_array_equal(poses.q_rad, clean.q_rad)
    np.testing.assert_array_equal(poses.smr_mm, clean.smr_mm)


def test_unreadable_file_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """(Tests may run as root, where chmod 000 does not stop reading: the refusal is simulated.)"""
    f = tmp_path / "locked.csv"
    f.write_text(CAMPAIGN.read_text())

    def denied(self: Path, *a: object, **k: object) -> str:
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "read_text", denied)
    with pytest.raises(UserError, match="locked.csv: cannot read: Permission denied"):
        measurements.read_poses(f)


# ---- issue 10: numbers, ranges, layouts, optional columns, outputs ------------------------------
@pytest.mark.parametrize(("cell", "message"), [
    ("4_5.1", "'4_5.1' is not a number"),  # float() would read 45.1
    ("\u0664\u0665", "is not a number"),  # Arabic-Indic digits: float() would read 45
    ("0x10", "is not a number"),
    ("nan", "is not a finite number"),
    ("-Infinity", "is not a finite number"),
    ("1e308", "'1e308' is outside the plausible range ±100000 mm"),
])
def test_cells_are_plain_decimal_numbers_in_range(tmp_path: Path, cell: str, message: str) -> None:
    lines = CAMPAIGN.read_text().splitlines()
    cells = lines[3].split(",")
    cells[9] = cell  # smr1_y_mm
    lines[3] = ",".join(cells)
    (tmp_path / "c.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(UserError, match=f"c.csv:4: column smr1_y_mm: .*{message}"):
        campaign_csv.read_campaign_csv(tmp_path / "c.csv")


def test_ranges_are_in_the_columns_own_unit(tmp_path: Path) -> None:
    """Series B joints are radians: 60 rad (3438°) passes the ±3600° joint range, 70 rad does not."""
    rows = [r.split(";") for r in SERIES_B.read_text().splitlines()]
    j = rows[0].index("elbow_joint")
    for value, ok in (("60", True), ("70", False)):
        rows[5][j] = value
        (tmp_path / "b.csv").write_text("\n".join(";".join(r) for r in rows) + "\n")
        if ok:
            measurements.read_poses(tmp_path / "b.csv", preset="ipa-ur10")
        else:
            with pytest.raises(UserError, match=r"b.csv:6: column elbow_joint: '70' is outside the plausible "
                                                r"range ±62.83\d* rad"):
                measurements.read_poses(tmp_path / "b.csv", preset="ipa-ur10")


def test_campaign_with_semicolons_and_decimal_commas_reads_like_the_original(tmp_path: Path) -> None:
    text = CAMPAIGN.read_text()
    (tmp_path / "s.csv").write_text(text.replace(",", ";").replace(".", ","))
    with pytest.raises(UserError, match="give --separator ';'"):
        measurements.read_poses(tmp_path / "s.csv")
    clean = measurements.read_poses(CAMPAIGN)
    other = measurements.read_poses(tmp_path / "s.csv", separator=";", decimal=",")
    np.testing.assert_array_equal(other.q_rad, clean.q_rad)
    np.testing.assert_array_equal(other.smr_mm, clean.smr_mm)
    with pytest.raises(UserError, match="a preset or mapping gives its own"):
        measurements.read_poses(SERIES_B, preset="ipa-ur10", separator=";")


def test_std_columns_of_a_mapping_are_optional(tmp_path: Path) -> None:
    rows = [r.split(";") for r in SERIES_B.read_text().splitlines()]
    keep = [i for i, c in enumerate(rows[0]) if "_std_" not in c]
    (tmp_path / "b.csv").write_text("\n".join(";".join(r[i] for i in keep) for r in rows) + "\n")
    full = measurements.read_poses(SERIES_B, preset="ipa-ur10")
    bare = measurements.read_poses(tmp_path / "b.csv", preset="ipa-ur10")
    np.testing.assert_array_equal(bare.S, full.S)
    assert "position_std_mm" in full.meta and "position_std_mm" not in bare.meta
    half = [i for i, c in enumerate(rows[0]) if c != "measurement_std_y"]
    (tmp_path / "h.csv").write_text("\n".join(";".join(r[i] for i in half) for r in rows) + "\n")
    with pytest.raises(UserError, match="missing columns measurement_std_y"):
        measurements.read_poses(tmp_path / "h.csv", preset="ipa-ur10")


@pytest.mark.parametrize(("override", "message"), [
    ({"convention": "5"}, "convention must be a non-empty string, got 5"),
    ({"separator": "5"}, "separator must be a non-empty string, got 5"),
    ({"model": "10"}, "model must be a non-empty string, got 10"),
    ({"name": "[1]"}, "name must be a non-empty string"),
    ({"std_position": "5"}, r"\[std\] position must be a list of 3 column names, got 5"),
])
def test_mapping_value_types_are_checked(tmp_path: Path, override: dict, message: str) -> None:
    text = (sixdof.PRESET_DIR / "ipa-ur10.toml").read_text()
    key, value = next(iter(override.items()))
    if key == "convention":
        text = text.replace('convention = "XYZ"', f"convention = {value}")
    elif key == "std_position":
        text = text.split("[std]")[0] + f"[std]\nposition = {value}\n"
    else:
        kept = [ln for ln in text.splitlines() if not ln.startswith(f"{key} =")]
        text = f"{key} = {value}\n" + "\n".join(kept)
    (tmp_path / "m.toml").write_text(text)
    with pytest.raises(UserError, match=message):
        sixdof.load_mapping(tmp_path / "m.toml")


def test_canonical_6dof_refuses_unknown_columns(tmp_path: Path) -> None:
    out = tmp_path / "k.csv"
    sixdof.write_6dof_csv(measurements.read_poses(SERIES_B, preset="ipa-ur10"), out)
    lines = out.read_text().splitlines()
    extra = [lines[0] + ",q0_deg", *(ln + ",1" for ln in lines[1:])]
    (tmp_path / "x.csv").write_text("\n".join(extra) + "\n")
    with pytest.raises(UserError, match="x.csv:1: not a canonical 6-DOF CSV header: unexpected columns q0"):
        measurements.read_poses(tmp_path / "x.csv")


def test_plate_files_hold_plain_numbers(tmp_path: Path) -> None:
    from calib.synthetic import default_holders_mm

    good = {"holders_mm": default_holders_mm().tolist()}
    cases = [
        ({"holders_mm": [[True, 0, 0], [60, 0, 0], [0, 50, 0]]}, "holders_mm must be three"),
        ({**good, "tool_mm": [0, 0, "5"]}, "tool_mm must be 3 numbers"),
        ({**good, "tool_mm": [1e9, 0, 0]}, "tool_mm: 1e\\+09 is outside the plausible range"),
    ]
    import json

    for doc, message in cases:
        (tmp_path / "p.json").write_text(json.dumps(doc))
        with pytest.raises(UserError, match=f"p.json: {message}"):
            plate.load_plate(tmp_path / "p.json")
    (tmp_path / "p.json").write_text('{"holders_mm": [[0, 0, 0], [60, 0, 0], [0, 50, NaN]]}')
    with pytest.raises(UserError, match="p.json: NaN is not a number JSON allows"):
        plate.load_plate(tmp_path / "p.json")
    (tmp_path / "p.json").write_text("[" * 50_000 + "]" * 50_000)
    with pytest.raises(UserError, match="p.json: nested too deeply"):
        plate.load_plate(tmp_path / "p.json")


def test_a_plate_that_does_not_fit_the_triplets_is_refused(tmp_path: Path) -> None:
    import json

    from calib.synthetic import default_holders_mm

    for scale, ok in ((1.0, True), (1 / 8, False)):
        (tmp_path / "p.json").write_text(json.dumps({"holders_mm": (default_holders_mm() * scale).tolist()}))
        if ok:
            poses = measurements.read_poses(CAMPAIGN, plate=tmp_path / "p.json")
            assert np.median(poses.meta["register_rms_mm"]) < 0.1
        else:
            with pytest.raises(UserError, match="p.json: the nominal holders do not fit the SMR triplets"):
                measurements.read_poses(CAMPAIGN, plate=tmp_path / "p.json")


def test_output_paths_that_must_not_be_written(tmp_path: Path) -> None:
    import os

    from collector.formats.output_paths import OutputError, check_output_path

    data = tmp_path / "data.csv"
    data.write_text("x\n")
    os.link(data, tmp_path / "alias.csv")
    (tmp_path / "link.csv").symlink_to(data)
    os.mkfifo(tmp_path / "fifo")
    ro = tmp_path / "ro.csv"
    ro.write_text("old\n")
    ro.chmod(0o444)
    refused = {
        str(data): "is also an input", str(tmp_path / "alias.csv"): "is also an input",
        str(tmp_path / "." / "data.csv"): "is also an input",
        str(tmp_path / "link.csv"): "is a symbolic link",
        str(tmp_path / "fifo"): "is a FIFO", "/dev/null": "is a character device",
        str(tmp_path): "is a folder",
        str(ro): r"is read-only \(mode 444\)", str(tmp_path / "no" / "x.csv"): "does not exist",
    }
    for out, message in refused.items():
        with pytest.raises(OutputError, match=message):
            check_output_path(out, [data, None])
    assert check_output_path(tmp_path / "new.csv", [data]) == tmp_path / "new.csv"
    (tmp_path / "old.csv").write_text("previous result\n")
    assert check_output_path(tmp_path / "old.csv", [data]) == tmp_path / "old.csv"  # overwriting is normal


def test_special_files_as_inputs_are_named(tmp_path: Path) -> None:
    import os

    os.mkfifo(tmp_path / "fifo.csv")
    with pytest.raises(UserError, match="fifo.csv: is a FIFO"):
        measurements.read_poses(tmp_path / "fifo.csv")
    with pytest.raises(UserError, match="/dev/null: is a character device"):
        measurements.read_poses("/dev/null")


def test_a_field_over_the_csv_limit_is_one_line(tmp_path: Path) -> None:
    lines = CAMPAIGN.read_text().splitlines()
    lines[4] = lines[4].replace(",", "," + "9" * 200_000, 1)
    (tmp_path / "c.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(UserError, match="c.csv:5: unreadable CSV: field larger than field limit"):
        measurements.read_poses(tmp_path / "c.csv")
