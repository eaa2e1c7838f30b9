"""The calibration table file: exact round trip, atomic save, and one-line errors for bad files."""

from __future__ import annotations

import copy
import json
import os
from dataclasses import replace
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
    assert d["schema"] == "localcal.table" and d["schema_version"] == 2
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
        (lambda d: d.update(schema_version=3), "unsupported schema_version 3"),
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
    _load_error(built, tmp_path, mutate, message)


def _load_error(built, tmp_path: Path, mutate, message: str) -> str:
    """The one-line error (naming the file) of loading the built table mutated by `mutate`."""
    d = built[0].to_json()
    mutate(d)
    path = _write(tmp_path, d)
    with pytest.raises(ValueError, match=message) as exc:
        table.load(path)
    assert str(path) in str(exc.value) and "\n" not in str(exc.value)
    return str(exc.value)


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


# ---- issue 10: what a table file may not hold --------------------------------------------------
def _big(d: dict) -> None:
    d["entries"][0]["target"] = 2**70


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (_big, r"entries\[0\]\.target is out of range"),
        (lambda d: d["entries"][1]["quality"].update(n_poses=10**30), r"\[1\]\.quality\.n_poses is out of"),
        (lambda d: d["global"].update(quality={}), r"global\.quality\.rot_rms_deg is missing"),
        (lambda d: d["global"].update(quality="fine"), r"global\.quality must be an object"),
        (lambda d: d["robot"].update(urdf_sha256=""), r"robot\.urdf_sha256 must be 64 hex digits"),
        (lambda d: d["robot"].update(name="/etc/passwd"), r"robot\.name must be a model name, not a path"),
        (lambda d: d["robot"].update(name="../robots/arm.urdf"), "not a path"),
        (lambda d: d["entries"][0]["X"].update(rotvec_deg=[1e200, 0, 0]), r"\[0\]\.X\.rotvec_deg is out of"),
        (lambda d: d["entries"][0]["Y"].update(rotvec_deg=[150.0, 150.0, 0]), "above 180 deg"),
        (lambda d: d["entries"][2]["target_pose"].update(t_mm=[1e308, 0, 0]), r"target_pose\.t_mm is out of"),
        (lambda d: d["entries"][0].update(q_deg=[1e308] * 6), r"entries\[0\]\.q_deg is out of"),
        (lambda d: d["global"]["X"].update(t_mm=[0, 0, 2e5]), r"global\.X\.t_mm is out of"),
        (lambda d: d["entries"][0]["domain"].update(radius_mm=-1.0), "radius_mm is out of"),
        (lambda d: d["entries"][0]["quality"].update(pos_rms_mm=True), "must be a finite number, got True"),
        (lambda d: d["entries"][0].update(target=False), "must be an integer, got False"),
        (lambda d: d.update(schema_version=True), "unsupported schema_version True"),
        (lambda d: d["entries"][1].update(target=d["entries"][0]["target"]), "has target 0 more than once"),
        (lambda d: d.update(entries=[]), "entries is empty"),
    ],
)
def test_implausible_tables_are_one_line_errors(built, tmp_path: Path, mutate, message: str) -> None:
    assert len(_load_error(built, tmp_path, mutate, message)) < 300


def test_hostile_json_is_one_line(built, tmp_path: Path) -> None:
    p = tmp_path / "deep.json"
    p.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ValueError, match="nested too deeply") as exc:
        table.load(p)
    assert "\n" not in str(exc.value)
    tab, _ = built
    text = json.dumps(tab.to_json()).replace('"target": 0,', '"target": ' + "9" * 5000 + ",", 1)
    p.write_text(text)
    with pytest.raises(ValueError) as exc:
        table.load(p)
    assert str(p) in str(exc.value) and len(str(exc.value)) < 300


def test_model_check_covers_flange_and_joint_names(built) -> None:
    tab, model = built
    other = copy.deepcopy(tab.robot)
    other["flange"] = "tool0"
    with pytest.raises(ValueError, match="flange frame 'tool0'"):
        replace(tab, robot=other).check_model(model)
    other = copy.deepcopy(tab.robot)
    other["joint_names"] = [f"j{i}" for i in range(6)]
    with pytest.raises(ValueError, match="joint names"):
        replace(tab, robot=other).check_model(model)
    other = copy.deepcopy(tab.robot)
    other["urdf_sha256"] = ""  # an empty hash no longer turns the check off
    with pytest.raises(ValueError, match="built for robot"):
        replace(tab, robot=other).check_model(model)


def test_binary_table_round_trips_and_is_small(built, tmp_path: Path) -> None:
    tab, _ = built
    path = table.save(tab, tmp_path / "b.json", binary=True)
    doc = json.loads(path.read_text())
    assert doc["entries"]["stored_in"] == "b.npz" and doc["arrays"]["file"] == "b.npz"
    back = table.load(path)
    for name in ("q_centre_rad", "X", "Y", "S_target", "domain_lo_rad", "radius_mm", "n_poses"):
        assert np.allclose(getattr(back, name), getattr(tab, name), atol=1e-12), name
    assert back.flags == tab.flags and back.target_id.tolist() == tab.target_id.tolist()
    with np.load(tmp_path / "b.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["q_deg"] = arrays["q_deg"].astype(np.float32)
    with pytest.raises(ValueError, match="q_deg must be"):
        table.CalibrationTable.from_json(doc, "b.json", arrays)
    arrays["q_deg"] = np.full_like(arrays["q_min_deg"], 1e300)
    with pytest.raises(ValueError, match=r"arrays q_deg\[0\] is not finite or out of"):
        table.CalibrationTable.from_json(doc, "b.json", arrays)


def test_a_wrong_entry_is_flagged_unusable() -> None:
    """A target whose plate was registered 21.8° turned (e.g. SMRs swapped in their holders): its local X
    disagrees with the global one; it is flagged deviates_from_global and never used by the correction,
    the other targets stay usable (the global fit is only mildly pulled by one bad group of twelve)."""
    from calib import se3
    from calib.dataset import PoseSet

    model = RobotModel.load("ur10")
    c = synthetic.make_campaign(model, n_targets=12, seed=5)
    P = c.poses
    S = P.S.copy()
    g = P.target == 2
    S[g] = S[g] @ se3.from_rotvec([0.0, 0.0, np.radians(21.8)], [0.0, 0.0, 0.0])
    tab = calibrate.build_table(PoseSet(P.q_rad, S, P.target, P.fiducial, None, "wrong"), model)
    k = int(np.flatnonzero(tab.target_id == 2)[0])
    assert "deviates_from_global" in tab.flags[k] and not tab.usable[k]
    assert tab.usable.sum() == 11
    assert all("deviates_from_global" not in f for i, f in enumerate(tab.flags) if i != k)
