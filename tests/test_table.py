"""The calibration table file: exact round trip, atomic save, and one-line errors for bad files."""

from __future__ import annotations

import json
import os
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

from calib import calibrate, synthetic, table
from calib.kinematics import RobotModel


@pytest.fixture(scope="module")
def built() -> tuple[table.CalibrationTable, RobotModel]:
    model = RobotModel.load("ur5e")
    c = synthetic.make_campaign(model, n_targets=6, seed=5)
    return calibrate.build_table(c.poses, model, c.plate, provenance="session-42"), model


def test_round_trip_is_exact(built, tmp_path: Path) -> None:
    tab, _ = built
    path = table.save(tab, tmp_path / "table.json")
    back = table.load(path)
    for name in ("X0", "Y0", "X", "Y", "S_target", "q_centre_rad", "domain_lo_rad", "domain_hi_rad"):
        assert np.abs(getattr(back, name) - getattr(tab, name)).max() < 1e-12, name
    for name in ("radius_mm", "rot_rms_rad", "pos_rms_mm"):
        assert np.allclose(getattr(back, name), getattr(tab, name), rtol=1e-14)
    assert np.allclose(back.sigma_rad, tab.sigma_rad, rtol=1e-14, equal_nan=True)
    assert np.array_equal(back.target_id, tab.target_id) and np.array_equal(back.n_poses, tab.n_poses)
    assert back.flags == tab.flags and back.robot == tab.robot and back.plate == tab.plate
    assert back.provenance["source"] == "session-42" and back.provenance["created_utc"].endswith("Z")
    assert back.provenance["software_version"] == metadata.version("localcal")
    assert back.flags[2] == tab.flags[2]
    # and the JSON is what the docstring says: degrees and mm with unit-suffixed keys
    d = json.loads(path.read_text())
    assert d["schema"] == "localcal.table" and d["schema_version"] == 1
    e = d["entries"][0]
    assert set(e) == {"target", "q_deg", "target_pose", "X", "Y", "domain", "quality"}
    assert np.allclose(e["q_deg"], np.degrees(tab.q_centre_rad[0]))
    assert set(e["X"]) == {"t_mm", "rotvec_deg"}


def test_save_is_atomic_and_overwrites(built, tmp_path: Path) -> None:
    tab, _ = built
    path = tmp_path / "t.json"
    path.write_text("old")
    table.save(tab, path)
    assert table.load(path).target_id.tolist() == tab.target_id.tolist()
    assert [p.name for p in tmp_path.iterdir()] == ["t.json"]  # no temporary left behind
    # a new table gets the mode any new file gets (not mkstemp's owner-only 0600)
    umask = os.umask(0o022)
    try:
        new = table.save(tab, tmp_path / "new.json")
    finally:
        os.umask(umask)
    assert new.stat().st_mode & 0o777 == 0o644


def _write(tmp_path: Path, d: dict) -> Path:
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(d))
    return p


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.update(schema="other"), "not a localcal table"),
        (lambda d: d.update(schema_version=2), "unsupported schema_version 2"),
        (lambda d: d.pop("global"), "global is missing"),
        (lambda d: d["entries"][1].pop("X"), r"entries\[1\]\.X is missing"),
        (lambda d: d["entries"][0].update(q_deg=[1, 2]), r"entries\[0\]\.q_deg must be a list of 6 numbers"),
        (lambda d: d["entries"][2]["Y"].update(t_mm=[0, "a", 0]), r"entries\[2\]\.Y\.t_mm must be a finite"),
        (lambda d: d["entries"][0]["quality"].update(flags="x"), "flags must be a list of strings"),
        (lambda d: d["entries"][0]["domain"].update(q_min_deg=[99.0] * 6, q_max_deg=[0.0] * 6),
         "q_min_deg >"),
        (lambda d: d.update(entries={}), "entries must be a list"),
        (lambda d: d["robot"].update(urdf_sha256=5), "robot.urdf_sha256 must be a string"),
        (lambda d: d["robot"].update(joint_names=["a", 2, "c", "d", "e", "f"]), "joint_names must be"),
        (lambda d: d["provenance"].pop("software_version"), "provenance.software_version is missing"),
        (lambda d: d["solver"].pop("name"), "solver.name is missing"),
    ],
)
def test_bad_files_give_one_line_errors(built, tmp_path: Path, mutate, message: str) -> None:
    tab, _ = built
    d = tab.to_json()
    mutate(d)
    path = _write(tmp_path, d)
    with pytest.raises(ValueError, match=message) as exc:
        table.load(path)
    assert str(path) in str(exc.value) and "\n" not in str(exc.value)


def test_corrupted_json_names_line_and_column(built, tmp_path: Path) -> None:
    tab, _ = built
    p = table.save(tab, tmp_path / "t.json")
    text = p.read_text()
    p.write_text(text[: len(text) // 2])  # a truncated file
    with pytest.raises(ValueError, match=r"invalid JSON at line \d+ column \d+"):
        table.load(p)
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ValueError, match="not a text file|invalid JSON"):
        table.load(p)
    with pytest.raises(FileNotFoundError, match="not found"):
        table.load(tmp_path / "missing.json")


def test_model_check(built) -> None:
    tab, model = built
    tab.check_model(model)
    with pytest.raises(ValueError, match="built for robot 'ur5e'"):
        tab.check_model(RobotModel.load("ur10"))
    with pytest.raises(ValueError, match="joints"):
        tab.check_model(RobotModel.load("kuka-lwr4p"))
