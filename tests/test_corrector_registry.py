"""calib.correctors as an extension point (issue 18 items 5-7): one registry whose names every command
uses, a toy corrector registered at run time seen through fit -> table -> correct, every pose of a
default-built table's correction with a predicted error and 95 % bounds, a corrector's coverage the
same alone and beside all the others, and the no-repeat headline medians of eval."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
from helpers import run

from calib import calibrate, correct, se3, synthetic
from calib import field as fld
from calib import table as tbl
from calib.correctors import registry
from calib.correctors.base import AtJoints, CVData, FieldName, FitData, HeldOutData, Pair, errors, pose_errors
from calib.correctors.coverage import REPEAT_DEG, PoseErrors
from calib.correctors.error_model import fit_error_model
from calib.correctors.holdout_eval import campaign as campaign_holdout
from calib.correctors.state import Fitted
from calib.fileio import DocChecker
from calib.kinematics import RobotModel
from calib.se3 import Array
from collector.services import offline

DATA = Path(__file__).parent / "data"
CAMPAIGN = DATA / "campaign_small.csv"


class ConstantOffset:
    """A toy corrector: X = X_0 shifted by the training poses' median residual translation (a part of
    its own in the table; the mean is zero for a least-squares X_0), Y = Y_0; its error model against the
    distance to the nearest training pose."""

    name: ClassVar[str] = "toy-offset"
    needs: ClassVar[frozenset[FieldName]] = frozenset()
    varies: ClassVar[bool] = True
    uses_entries: ClassVar[bool] = False

    @staticmethod
    def _offset(R: Array, S: Array, g: Pair) -> Array:
        return np.asarray(np.median(fld.residuals(R, S, g.X, g.Y)[:, :3, 3], axis=0), dtype=float)

    @staticmethod
    def _X(X0: Array, t: Array) -> Array:
        E = np.eye(4)
        E[:3, 3] = t
        return np.asarray(X0 @ E, dtype=float)

    def fit(self, data: FitData) -> object | None:
        return self._offset(data.R, data.S, data.g)

    def cross_validate(self, data: CVData, part: object | None) -> PoseErrors:
        r = fld.residuals(data.R, data.S, data.g.X, data.g.Y)[:, :3, 3]
        keep = np.arange(len(r))  # each CV pose predicted without itself
        X = np.stack([self._X(data.g.X, np.median(r[keep != i], axis=0)) for i in data.cv])
        eta, p = errors(data.R_cv, data.S_cv, X, data.g.Y)
        data.models[self.name] = em = fit_error_model(data.near, p, eta, cap=data.models["global"])
        return pose_errors(eta, p, *em.predict(data.near), em, np.zeros(len(p)), data.inside)

    def judge(self, data: HeldOutData) -> PoseErrors:
        t = np.asarray(data.parts[self.name])
        eta, p = errors(data.R, data.S, self._X(data.g.X, t), data.g.Y)
        em = data.models[self.name]
        return pose_errors(eta, p, *em.predict(data.near), em, np.zeros(len(p)), data.inside)

    def at(self, state: Fitted, q: Array, model: RobotModel | None) -> AtJoints:
        em = state.error_models[self.name]
        X = np.broadcast_to(self._X(state.X0, np.asarray(state.parts[self.name])), (len(q), 4, 4))
        return AtJoints(X, state.Y0, em.output(*em.predict(state.region.nearest(q))), np.zeros(len(q), bool))

    def part_to_json(self, part: object) -> dict[str, object]:
        return {"t_mm": [float(v) for v in np.asarray(part)]}

    def part_from_json(self, doc: dict[str, object]) -> object:
        return np.asarray(doc["t_mm"], dtype=float)

    def validate(self, v: DocChecker, correctors: dict[str, object], n: int) -> None:
        parts = correctors.get("parts")
        if isinstance(parts, dict) and self.name in parts:
            v.vec(v.key(v.obj(parts[self.name], f"correctors.parts.{self.name}"), "t_mm"), 3,
                  f"correctors.parts.{self.name}.t_mm", 1e3)


@pytest.fixture()
def toy():
    registry.register(ConstantOffset())
    yield ConstantOffset.name
    registry.unregister(ConstantOffset.name)


@pytest.fixture(scope="module")
def ur10() -> RobotModel:
    return RobotModel.load("ur10")


@pytest.fixture(scope="module")
def cell(ur10: RobotModel) -> synthetic.Campaign:
    return synthetic.make_campaign(ur10, n_targets=8, seed=7)


def test_a_registered_corrector_goes_through_fit_table_and_correct(toy: str, cell, ur10, tmp_path) -> None:
    assert toy in registry.names() and toy in registry.choices()
    with pytest.raises(ValueError, match="taken"):
        registry.register(ConstantOffset())
    tab = calibrate.build_table(cell.poses, ur10, cell.plate)
    offline_tab = offline.build(cell.poses, ur10, corrector=toy)  # the service's check is the registry's
    assert offline_tab.correctors is not None and offline_tab.correctors["default"] == toy
    from calib.correctors import attach
    attach(tab, cell.poses, ur10, toy)
    doc = tab.correctors
    assert doc is not None and toy in doc["error_models"] and toy in doc["cross_validation"]
    t = np.asarray(doc["parts"][toy]["t_mm"])
    path = tbl.save(tab, tmp_path / "t.json", binary=False)
    back = tbl.load(path)
    ti = np.flatnonzero(cell.poses.is_target_pose)
    T_S = cell.poses.S[ti]
    cr = correct.correct(back, T_S, ur10, q_seed=cell.poses.q_rad[ti])  # the table's default: the toy
    assert cr.corrector == toy and cr.ik_ok.all()
    E = np.eye(4)
    E[:3, 3] = t
    want = back.Y0 @ T_S @ se3.inv(back.X0 @ E)
    assert np.abs(cr.T_R - want).max() < 1e-9
    assert cr.bound95_p_mm is not None and cr.p_pred_mm is not None
    assert (cr.bound95_p_mm >= cr.p_pred_mm).all() and (cr.p_pred_mm > 0).all()
    # the offset moves the plate: the toy is no global calibration in disguise
    assert np.linalg.norm(t) > 1e-3
    # its part is checked by its own validate; an unknown corrector's part is refused
    bad = json.loads(path.read_text())
    bad["correctors"]["parts"][toy]["t_mm"] = [1.0, 2.0]
    with pytest.raises(ValueError, match=f"correctors.parts.{toy}.t_mm"):
        tbl.CalibrationTable.from_json(bad)
    bad["correctors"]["parts"] = {"kriging": {}}
    with pytest.raises(ValueError, match="correctors.parts.kriging"):
        tbl.CalibrationTable.from_json(bad)
    # and an evaluation judges it beside the others, at the same targets
    h = campaign_holdout(calibrate.solve_campaign(cell.poses, ur10, cell.plate), names=("global", toy))
    f = h.to_dict(per_pose=False)
    assert set(f) == {"global", toy} and f[toy]["n"] == f["global"]["n"] == len(ti)


def test_an_unregistered_corrector_table_is_refused(toy: str, cell, ur10) -> None:
    tab = calibrate.build_table(cell.poses, ur10, cell.plate)
    from calib.correctors import attach
    doc = attach(tab, cell.poses, ur10, toy).to_json()
    registry.unregister(toy)
    try:
        with pytest.raises(ValueError, match="correctors.default"):
            tbl.CalibrationTable.from_json(doc)
    finally:
        registry.register(ConstantOffset())


def test_default_table_correct_predicts_error_and_bounds(tmp_path: Path, capsys, cell) -> None:
    """item 7: `build` without --corrector, then `correct`: every pose has p_pred_mm, bound95_p_mm,
    eta_pred_deg, bound95_eta_deg, whatever the corrector (the table's default, global, field-idw)."""
    table = tmp_path / "t.json"
    code, _, err = run(["build", str(CAMPAIGN), "--robot", "ur10", "-o", str(table)], capsys)
    assert code == 0, err
    ti = np.flatnonzero(cell.poses.is_target_pose)
    rv = np.degrees(se3.to_rotvec(cell.poses.S[ti]))
    poses = tmp_path / "p.csv"
    lines = [",".join(f"{v:.6f}" for v in (*T[:3, 3], *r)) for T, r in zip(cell.poses.S[ti], rv, strict=True)]
    poses.write_text("x_mm,y_mm,z_mm,rx_deg,ry_deg,rz_deg\n" + "\n".join(lines) + "\n")
    keys = ("p_pred_mm", "bound95_p_mm", "eta_pred_deg", "bound95_eta_deg")
    for extra in ([], ["--corrector", "global"], ["--corrector", "field-idw"]):
        code, out, err = run(["correct", str(table), str(poses), "--json", *extra], capsys)
        assert code == 0, err
        rows = json.loads(out)["poses"]
        assert len(rows) == len(ti)
        for r in rows:
            assert all(isinstance(r[k], float) and r[k] > 0 for k in keys), (extra, r)
            assert r["bound95_p_mm"] >= r["p_pred_mm"] and r["bound95_eta_deg"] >= r["eta_pred_deg"]
    code, out, err = run(["correct", str(table), str(poses)], capsys)
    assert code == 0, err
    assert all(k in out for k in keys)  # the readable output: a table of its own, one row per pose
    shown = out[out.index("bound95_eta_deg"):].splitlines()[2:2 + len(ti)]
    assert len(shown) == len(ti) and all(len(r.split()) == 6 for r in shown)


def test_a_correctors_coverage_does_not_depend_on_the_others(ur10) -> None:
    """item 4: nearest-local's (and field-idw's) figures are the same alone as with every corrector (the
    GP field, whose disagreement with them is their predicted error, is fitted for them too)."""
    c = synthetic.make_campaign(ur10, n_targets=5, n_fiducials=9, seed=1)
    sol = calibrate.solve_campaign(c.poses, ur10, c.plate)
    every = campaign_holdout(sol, model=ur10).to_dict(per_pose=True)
    for name in ("nearest-local", "field-idw"):
        alone = campaign_holdout(sol, names=(registry.GLOBAL, name), model=ur10).to_dict(per_pose=True)
        assert alone[name] == every[name], name
        assert alone["global"] == every["global"]


def test_eval_gives_the_no_repeat_medians_beside_all_pose_ones(ur10, capsys, tmp_path: Path) -> None:
    """item 6: test poses with an exact repeat in training are counted apart: the medians over the
    others, and how many there are, in the JSON and the readable output."""
    d = synthetic.make_dense(ur10, 150, seed=2)
    dup = np.arange(60)  # 60 poses measured twice: a test pose among them may have its twin in training
    p = d.poses
    poses = replace(p, q_rad=np.concatenate([p.q_rad, p.q_rad[dup]]), S=np.concatenate([p.S, p.S[dup]]),
                    target=np.concatenate([p.target, p.target[dup]]),
                    fiducial=np.concatenate([p.fiducial, p.fiducial[dup]]), smr_mm=None)
    ev = offline.evaluate(poses, ur10, holdout=40, neighbours=8)
    nr, cs = ev["no_repeat"], ev["correctors"]
    test = offline.evaluation.holdout_split(len(poses), 40, 0, 8)
    train = np.setdiff1d(np.arange(len(poses)), test)
    near = np.abs(poses.q_rad[test][:, None] - poses.q_rad[train][None]).sum(-1).min(1)
    far = np.degrees(near) >= REPEAT_DEG
    assert 0 < far.sum() < len(test) and nr["n_no_repeat"] == int(far.sum()) and nr["n"] == len(test)
    for name, key in (("global", "p_global_median_mm"), ("nearest-local", "p_local_median_mm")):
        per = np.asarray(offline.evaluation.holdout_correctors(poses, ur10, 40, N=8, names=(name,))
                         .to_dict()[name]["per_pose"]["p_mm"])
        assert nr[key] == pytest.approx(float(np.median(per[far])))
        assert cs[name]["p_median_no_repeat_mm"] == nr[key] and cs[name]["n_no_repeat"] == int(far.sum())
    from collector.reporting import report
    report.print_renderable(report.render_comparison(ev))
    out = capsys.readouterr().out
    assert f"the {int(far.sum())} of 40" in out and "p_mm no-rep" in out
    assert f"{nr['p_local_median_mm']:.3f}" in out
