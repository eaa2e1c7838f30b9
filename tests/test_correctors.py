"""Every corrector behind one API (calib.correctors): hold-out figures over all test poses, campaigns
against the known truth inside and between target domains, table state, correction and real data."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from calib import calibrate, correct, correctors, evaluation, field, se3, synthetic
from calib import table as tbl
from calib.errors import InputError
from calib.kinematics import RobotModel
from collector.data import IPA_UR10
from collector.formats import measurements
from collector.services import offline

SERIES_B = IPA_UR10 / "series_B_joint_configurations.csv"


@pytest.fixture(scope="module")
def ur10() -> RobotModel:
    return RobotModel.load("ur10")


@pytest.fixture(scope="module")
def dense(ur10: RobotModel) -> synthetic.Campaign:
    return synthetic.make_dense(ur10, 360, seed=4)


@pytest.fixture(scope="module")
def dense_holdout(dense: synthetic.Campaign, ur10: RobotModel) -> correctors.CorrectorHoldout:
    return evaluation.holdout_correctors(dense.poses, ur10, H=60, seed=1, N=16)


def test_holdout_counts_every_test_pose(dense: synthetic.Campaign, ur10: RobotModel, dense_holdout) -> None:
    h = dense_holdout
    d = h.to_dict()
    assert set(d) == set(correctors.CHOICES)
    ref = evaluation.holdout_evaluation(dense.poses, ur10, H=60, seed=1, N=16)
    assert np.array_equal(h.test_index, ref.test_index)
    for name, f in d.items():
        assert f["n"] == 60 and len(f["per_pose"]["p_mm"]) == 60
        assert f["p_median_mm"] == pytest.approx(float(np.median(f["per_pose"]["p_mm"])))
        assert f["p_p90_mm"] == pytest.approx(float(np.quantile(f["per_pose"]["p_mm"], 0.9)))
        assert set(f["per_pose"]) >= {"p_mm", "eta_deg", "p_pred_mm", "eta_pred_deg", "fallback"}
        assert f["n_fallback"] == sum(f["per_pose"]["fallback"]), name
    # nearest-local is the paper's method: the same errors as the plain hold-out, degenerate → global
    nl = h.errors["nearest-local"]
    deg = ref.degenerate
    assert np.allclose(nl.p_mm, np.where(deg, ref.p_global_mm, ref.p_local_mm))
    assert d["nearest-local"]["n_fallback"] == int(deg.sum())
    assert np.allclose(h.errors["global"].p_mm, ref.p_global_mm)
    # worse than global is counted per pose (eta or p)
    g = h.errors["global"]
    for name, e in h.errors.items():
        assert d[name]["n_worse_than_global"] == int(((e.eta_rad > g.eta_rad) | (e.p_mm > g.p_mm)).sum())
    # auto is the lowest cross-validated median p, and its test figures are that corrector's
    best = min(correctors.NAMES, key=lambda n: h.cv[n]["p_median_mm"])
    assert h.auto == best and d["auto"]["chosen"] == best
    assert d["auto"]["p_median_mm"] == d[best]["p_median_mm"]


def test_field_beats_global_against_the_truth_and_its_bound_holds(dense: synthetic.Campaign,
                                                                   dense_holdout) -> None:
    d = dense_holdout.to_dict()
    assert d["field"]["p_median_mm"] < 0.5 * d["global"]["p_median_mm"]
    assert d["field"]["n_fallback"] == 0
    for name in correctors.NAMES:
        assert 0.8 <= d[name]["bound95_coverage"] <= 1.0, name


def test_solver_refine_changes_the_holdout(dense: synthetic.Campaign, ur10: RobotModel) -> None:
    a = evaluation.holdout_evaluation(dense.poses, ur10, H=20, seed=0, N=16)
    b = evaluation.holdout_evaluation(dense.poses, ur10, H=20, seed=0, N=16, solver="shah+refine")
    assert not np.allclose(a.p_local_mm, b.p_local_mm) and not np.allclose(a.p_global_mm, b.p_global_mm)
    # the refinement minimises the residuals: its fits are no worse on their own poses
    R = ur10.fk(dense.poses.q_rad)
    train = np.setdiff1d(np.arange(len(dense.poses)), a.test_index)
    ga = calibrate.global_calibration(R[train], dense.poses.S[train])
    gb = calibrate.global_calibration(R[train], dense.poses.S[train], solver="shah+refine")
    assert gb.pos_rms_mm <= ga.pos_rms_mm * (1 + 1e-9)


@pytest.fixture(scope="module")
def cell(ur10: RobotModel) -> tuple[synthetic.Campaign, tbl.CalibrationTable]:
    c = synthetic.make_campaign(ur10, n_targets=16, seed=3)
    tab = calibrate.build_table(c.poses, ur10, c.plate)
    correctors.attach(tab, c.poses, ur10, "field")
    return c, tab


def _reached(c: synthetic.Campaign, q: np.ndarray, T_S: np.ndarray) -> np.ndarray:
    reached = c.truth.sensor_pose(q)
    return np.linalg.norm(reached[:, :3, 3] - T_S[:, :3, 3], axis=1)


def test_field_against_truth_inside_and_between_target_domains(cell, ur10: RobotModel) -> None:
    c, tab = cell
    ti = np.flatnonzero(c.poses.is_target_pose)
    inside, between = synthetic.probe_joints(c.poses.q_rad[ti])  # between: half-way to the nearest target
    res, pred = {}, {}
    for label, q in (("inside", inside), ("between", between)):
        T_S = c.truth.sensor_pose(q)
        for name in ("global", "nearest-local", "field"):
            cr = correct.correct(tab, T_S, ur10, corrector=name, q_seed=q)
            assert cr.ik_ok.mean() > 0.9
            res[label, name] = float(np.median(_reached(c, cr.q_rad, T_S)[cr.ik_ok]))
            pred[label, name] = float(np.median(cr.p_pred_mm[cr.ik_ok]))
    assert res["inside", "field"] <= res["inside", "nearest-local"]
    assert res["inside", "nearest-local"] < 0.3 * res["inside", "global"]
    # measured: inside 0.004 vs 0.18 mm, between 0.005 vs 1.3 mm (nearest-local falls back to global
    # there); the simulated arm's errors lie in the span of the field's arm trend, hence so small
    assert res["between", "field"] < 0.05 * res["between", "nearest-local"], res
    # what correct predicts for nearest-local (its disagreement with the table's field) against the truth
    assert abs(pred["inside", "nearest-local"] / res["inside", "nearest-local"] - 1) < 0.3, (pred, res)


def test_campaign_correctors_at_the_targets(cell, ur10: RobotModel) -> None:
    c, _ = cell
    h = evaluation.campaign_correctors(c.poses, ur10)
    d = h.to_dict()
    cmp = evaluation.compare(c.poses, ur10)
    assert all(f["n"] == len(cmp.target_ids) for f in d.values())
    assert np.allclose(h.errors["global"].p_mm, cmp.p_global_mm)
    assert d["field"]["p_median_mm"] < 0.3 * d["global"]["p_median_mm"]
    # the targets lie outside their fiducials' cloud (the paper's pattern moves joints 1-2 one way only):
    # the field's bound still holds there, fitted on the fiducials alone
    assert d["field"]["p_median_mm"] < d["nearest-local"]["p_median_mm"] and d["auto"]["chosen"] == "field"
    assert d["field"]["bound95_coverage"] >= 0.8, d["field"]
    # nearest-local's and field-idw's predictions are their disagreement with the field: right at the
    # targets too (leaving one fiducial out predicted half nearest-local's error there: bound at 23-73 %)
    for name in ("nearest-local", "field-idw"):  # field-idw's distance model held at 75 % here
        f = d[name]
        assert f["bound95_coverage"] >= 0.85 and abs(f["p_pred_median_mm"] / f["p_median_mm"] - 1) < 0.3, f


def test_table_with_correctors_round_trips_binary_and_checks_its_companion(cell, ur10: RobotModel,
                                                                         tmp_path: Path) -> None:
    c, tab = cell
    T_S, q5 = c.poses.S[c.poses.is_target_pose][:5], c.poses.q_rad[c.poses.is_target_pose][:5]
    want = correct.correct(tab, T_S, ur10, corrector="field", q_seed=q5)
    for binary in (False, True):
        path = tbl.save(tab, tmp_path / f"t{binary}.json", binary=binary)
        assert (tmp_path / f"t{binary}.npz").exists() == binary
        back = tbl.load(path)
        assert back.correctors["default"] == "field" and back.default_corrector == "field"
        got = correct.correct(back, T_S, ur10, q_seed=q5)
        assert got.corrector == "field"
        assert np.allclose(got.T_R, want.T_R, atol=1e-9) and np.allclose(got.p_pred_mm, want.p_pred_mm)
    npz = tmp_path / "tTrue.npz"
    data = bytearray(npz.read_bytes())
    data[-10] ^= 0xFF
    npz.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"arrays\.sha256 does not match tTrue\.npz"):
        tbl.load(tmp_path / "tTrue.json")
    npz.unlink()
    with pytest.raises(ValueError, match="which is missing"):
        tbl.load(tmp_path / "tTrue.json")
    d = json.loads((tmp_path / "tTrue.json").read_text())
    d["arrays"]["file"] = "../elsewhere.npz"
    (tmp_path / "tTrue.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match="beside the table"):
        tbl.load(tmp_path / "tTrue.json")


def test_a_plain_table_refuses_other_correctors(ur10: RobotModel) -> None:
    c = synthetic.make_campaign(ur10, n_targets=4, seed=1)
    tab = calibrate.build_table(c.poses, ur10, c.plate)
    with pytest.raises(ValueError, match="needs a table built with it"):
        correct.correct(tab, c.poses.S[:2], ur10, corrector="field")
    with pytest.raises(ValueError, match="unknown corrector"):
        correct.correct(tab, c.poses.S[:2], ur10, corrector="kriging")


@pytest.fixture(scope="module")
def series_b() -> tuple:
    return measurements.read_poses(SERIES_B, preset="ipa-ur10"), RobotModel.load("ur10")


def test_series_b_every_corrector(series_b: tuple) -> None:
    """Measured on real data (seed 0, H 200): figures over all 200 poses; the field halves the local error,
    and its arm trend earns its place (the GP alone, without the robot model: 0.18 vs 0.13 mm)."""
    poses, model = series_b
    d = evaluation.holdout_correctors(poses, model, H=200, seed=0, N=16).to_dict()
    test = evaluation.holdout_split(len(poses), 200, 0, 16)
    bare = correctors.holdout(poses.q_rad, model.fk(poses.q_rad), poses.S, test, names=("global", "field"))
    assert d["field"]["p_median_mm"] < 0.85 * bare.to_dict()["field"]["p_median_mm"]
    assert d["global"]["n"] == d["field"]["n"] == 200
    assert d["nearest-local"]["n_fallback"] > 0  # degenerate neighbourhoods exist on this grid data
    assert d["field"]["p_median_mm"] < 0.75 * d["nearest-local"]["p_median_mm"] < d["global"]["p_median_mm"]
    assert d["field"]["eta_median_deg"] < d["nearest-local"]["eta_median_deg"]
    assert d["field"]["n_worse_than_global"] < d["nearest-local"]["n_worse_than_global"]
    for name in correctors.NAMES:
        assert 0.85 <= d[name]["bound95_coverage"] <= 0.99, name


@pytest.mark.parametrize("name", ["field-idw", "field"])
def test_series_b_correct_lands_where_eval_predicts(series_b: tuple, name: str) -> None:
    """Build on the training poses, correct the held-out measured poses with the joints known roughly
    (±10°): same arm configuration, no extra turns, and the plate where eval says (within 10 %)."""
    poses, model = series_b
    test = evaluation.holdout_split(len(poses), 200, 0, 16)
    train = poses.subset(~np.isin(np.arange(len(poses)), test))
    tab = offline.build(train, model, corrector=name)
    ev = evaluation.holdout_correctors(poses, model, H=200, seed=0, N=16, names=("global", name))
    qm = poses.q_rad[test]
    seed = qm + np.radians(10.0) * np.random.default_rng(1).uniform(-1, 1, qm.shape)
    cr = correct.correct(tab, poses.S[test], model, corrector=name, q_seed=seed)
    assert cr.ik_ok.all()
    assert np.degrees(np.abs(cr.q_rad - qm)).max() < 5.0  # same configuration, no 360° wraps
    at = lambda q: (model.fk(q) @ tab.X0)[:, :3, 3]  # noqa: E731  the plate through the nominal model
    plate = np.linalg.norm(at(cr.q_rad) - at(qm), axis=1)
    want = ev.to_dict()[name]["p_median_mm"]
    assert abs(np.median(plate) - want) <= 0.1 * want
    # a table that holds the same poses in two elbow configurations: without joints the pose alone
    # cannot say which, and the answer is one of the table's configurations, never a wound-up wrist
    blind = correct.correct(tab, poses.S[test], model, corrector=name)
    dq = np.abs(blind.q_rad - qm)
    assert not np.any(np.abs(dq[blind.ik_ok] - 2 * np.pi) < np.radians(5))


def test_offline_neighbours_on_a_campaign_is_an_error(cell, ur10: RobotModel) -> None:
    from collector.errors import UserError

    c, _ = cell
    with pytest.raises(UserError, match="--neighbours"):
        offline.evaluate(c.poses, ur10, neighbours=8)
    with pytest.raises(UserError, match="--neighbours"):
        offline.build(c.poses, ur10, neighbours=8)
    out = offline.evaluate(c.poses, ur10, holdout=40, neighbours=8, corrector="global")
    assert out["neighbours"] == 8 and set(out["correctors"]) == {"global"}


def test_corrected_pose_is_the_field_transform(cell, ur10: RobotModel) -> None:
    """T_R = Y_0 T_S (X_0 E(q))^-1 at the returned joints q (the fixed point has converged)."""
    c, tab = cell
    ti = np.flatnonzero(c.poses.is_target_pose)[:6]
    cr = correct.correct(tab, c.poses.S[ti], ur10, corrector="field", q_seed=c.poses.q_rad[ti])
    st = correctors.state_of(tab, ur10)
    Xq = st.correction("field", cr.q_rad).X
    expect = tab.Y0 @ c.poses.S[ti] @ se3.inv(Xq)
    assert np.abs(cr.T_R[:, :3, 3] - expect[:, :3, 3]).max() < 1e-3
    assert np.abs(ur10.fk(cr.q_rad) - cr.T_R).max() < 1e-5


def test_a_bound_is_never_below_its_prediction(ur10: RobotModel) -> None:
    """The shipped campaign's GP field is cautious (its 95 % factor is below 1): the predicted error is
    scaled by the cross-validated median factor, so it never exceeds the 95 % bound."""
    poses = measurements.read_poses(Path(__file__).parent / "data" / "campaign_small.csv")
    tab = offline.build(poses, ur10, corrector="auto")
    ti = np.flatnonzero(poses.is_target_pose)
    for name in correctors.NAMES:
        cr = correct.correct(tab, poses.S[ti], ur10, corrector=name, q_seed=poses.q_rad[ti])
        ok = np.isfinite(cr.p_pred_mm)
        assert ok.all() and (cr.bound95_p_mm >= cr.p_pred_mm).all(), name


def test_coverage_by_distance_bands_partition_the_test_poses(dense_holdout) -> None:
    d = dense_holdout.to_dict(per_pose=False)
    for name, f in d.items():
        bands = f["coverage_by_distance"]
        assert [b["from_deg"] for b in bands] == [0.0, correctors.REPEAT_DEG, 20.0, 40.0]
        assert sum(b["n"] for b in bands) == f["n"], name
        e = dense_holdout.errors[name]
        far = np.degrees(e.nearest_rad) >= correctors.REPEAT_DEG
        assert f["n_no_repeat"] == int(far.sum())
        for b in bands:
            hi = np.inf if b["to_deg"] is None else b["to_deg"]
            sel = (np.degrees(e.nearest_rad) >= b["from_deg"]) & (np.degrees(e.nearest_rad) < hi)
            assert b["n"] == int(sel.sum())
            if b["n"]:
                cov = float(np.mean(e.p_mm[sel] <= e.bound95_p_mm[sel]))
                assert b["bound95_coverage"] == pytest.approx(cov)


def test_field_drops_each_component_it_predicts_worse_than_global() -> None:
    rng = np.random.default_rng(3)
    E = field.from_vec(np.concatenate([rng.normal(0, 0.3, (4, 3)), rng.normal(0, 1e-3, (4, 3))], 1))
    glob = (np.full(4, 1.0), np.full(4, 1e-3), np.full(4, 3.0), np.full(4, 3e-3))
    mine = (np.array([0.2, 2.0, 0.2, 2.0]), np.array([1e-4, 1e-4, 5e-3, 5e-3]), np.full(4, 0.5),
            np.full(4, 4e-4))
    E2, out, fb = correctors.component_fallback(E, mine, glob)
    assert fb.tolist() == [False, True, True, True]
    assert np.allclose(E2[[0, 2], :3, 3], E[[0, 2], :3, 3]) and np.allclose(E2[[1, 3], :3, 3], 0.0)
    assert np.allclose(E2[[0, 1], :3, :3], E[[0, 1], :3, :3]) and np.allclose(E2[[2, 3], :3, :3], np.eye(3))
    # what is reported for a dropped component is the global calibration's prediction and bound
    assert out[0].tolist() == [0.2, 1.0, 0.2, 1.0] and out[2].tolist() == [0.5, 3.0, 0.5, 3.0]
    assert out[1].tolist() == [1e-4, 1e-4, 1e-3, 1e-3] and out[3].tolist() == [4e-4, 4e-4, 3e-3, 3e-3]



def test_a_correction_below_snr_min_is_worse_than_none_at_5_percent_of_poses() -> None:
    """item 3: the field's smallest signal-to-noise threshold is where a correction with an isotropic
    error of its predicted size leaves a pose worse than no correction with probability WORSE_MAX (Monte
    Carlo), and component_fallback keeps only what is above it."""
    from calib.correctors.field_gp import SNR_MIN, WORSE_MAX

    rng = np.random.default_rng(5)
    for snr, want in ((SNR_MIN, WORSE_MAX), (1.0, 0.193)):
        r_hat = np.array([snr, 0.0, 0.0])
        e = rng.normal(0.0, 1.0 / np.sqrt(3.0), (200_000, 3))  # rms 1
        worse = np.linalg.norm(e, axis=1) > np.linalg.norm(r_hat - e, axis=1)
        assert worse.mean() == pytest.approx(want, abs=0.004), snr
    E = field.from_vec(np.array([[1.0, 0, 0, 0, 0, 0], [3.0, 0, 0, 0, 0, 0]]))
    mine = (np.full(2, 1.0), np.full(2, 1e-4), np.full(2, 2.0), np.full(2, 2e-4))
    glob = (np.full(2, 5.0), np.full(2, 1e-3), np.full(2, 9.0), np.full(2, 2e-3))
    E2, _, fb = correctors.component_fallback(E, mine, glob, (SNR_MIN, SNR_MIN))
    assert fb.tolist() == [True, True]  # the first's translation, both rotations (zero: nothing to apply)
    assert np.allclose(E2[0, :3, 3], 0.0) and np.allclose(E2[1, :3, 3], [3.0, 0, 0])


def test_bound_factors_grow_with_the_distance_and_each_kind_of_query_counts() -> None:
    """item 4: the factors by distance are the largest of each CV set's (ordinary, left-out groups,
    isolated poses), never tighten away from the data, and a far set says nothing next to it."""
    from calib.correctors.error_model import DistanceFactors, ErrorModel, with_distance

    rng = np.random.default_rng(0)
    near = (rng.uniform(0, 0.1, 200), np.abs(rng.normal(0, 1, 200)), np.abs(rng.normal(0, 1e-3, 200)),
            np.ones(200), np.full(200, 1e-3))
    d_far = rng.uniform(0.5, 1.5, 200)  # errors growing with the distance, raw predictions not
    far = (d_far, np.abs(rng.normal(0, 1, 200)) * 4 * d_far, np.abs(rng.normal(0, 1e-3, 200)), np.ones(200),
           np.full(200, 1e-3))
    m = with_distance(ErrorModel(from_variance=True), [near, far])
    bd = m.by_distance
    assert bd is not None and (np.diff(bd.d_rad) >= 0).all()
    for c in (bd.c50_p, bd.c95_p, bd.c50_eta, bd.c95_eta):
        assert (np.diff(c) >= 0).all()
    # next to the data the ordinary CV's factor (|N(0, 1)|: 95th percentile ~1.96), far away the far set's
    assert bd.at(np.array([0.05]))[1][0] == pytest.approx(1.96, abs=0.4)
    assert bd.at(np.array([1.4]))[1][0] > 8.0
    _, _, bound, _ = m.output(np.ones(2), np.full(2, 1e-3), np.array([0.05, 1.4]))
    assert bound[1] > 4 * bound[0]
    assert m.c95_p == pytest.approx(float(bd.c95_p[-1]))  # no distance known: the safe side
    back = ErrorModel.from_dict(m.to_dict())
    assert isinstance(back.by_distance, DistanceFactors) and np.allclose(back.by_distance.c95_p, bd.c95_p)


def test_the_far_cross_validation_leaves_whole_groups_out(dense: synthetic.Campaign) -> None:
    from calib.correctors.group_cv import far_cv

    q = dense.poses.q_rad
    f = far_cv(q, np.broadcast_to(np.eye(4), (len(q), 4, 4)), None)
    assert f is not None and f.isolated.any() and (~f.isolated).any()
    for g in np.unique(f.group):
        sel = f.group == g
        kept = f.kept(int(g))
        assert not np.isin(f.idx[sel], kept).any()  # no pose predicted from itself or its group
        d = np.abs(q[f.idx[sel]][:, None] - q[kept][None]).sum(-1).min(1)
        assert np.allclose(f.near[sel], d)
    # the far queries are farther from their data than a left-out single pose is from its neighbours
    one = np.sort(np.abs(q[:, None] - q[None]).sum(-1), axis=1)[:, 1]
    assert np.median(f.near) > 1.3 * np.median(one)


def test_a_table_refuses_a_bad_factor_by_distance(cell, tmp_path: Path) -> None:
    _, tab = cell
    path = tbl.save(tab, tmp_path / "t.json")
    doc = json.loads(path.read_text())
    em = doc["correctors"]["error_models"]["field"]
    assert em["by_distance"] is not None
    em["by_distance"]["c95_eta"][0] = -1.0
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=r"error_models\.field\.by_distance\.c95_eta"):
        tbl.load(path)


def test_build_dense_is_the_table_then_its_correctors(dense: synthetic.Campaign, ur10: RobotModel) -> None:
    """build_dense (the table's local calibrations in a thread beside the corrector state) builds what
    build_dense_table then attach build, to the bit."""
    import dataclasses

    from calib.correctors.state import build_dense

    a = correctors.attach(calibrate.build_dense_table(dense.poses, ur10, N=16), dense.poses, ur10, "field")
    b = build_dense(dense.poses, ur10, "field", N=16)
    assert json.dumps(a.correctors, sort_keys=True) == json.dumps(b.correctors, sort_keys=True)
    assert a.arrays.keys() == b.arrays.keys()
    assert all(np.array_equal(a.arrays[k], b.arrays[k]) for k in a.arrays)
    for f in dataclasses.fields(a):
        if f.name not in ("correctors", "arrays", "provenance"):  # provenance: the build's time
            x, y = getattr(a, f.name), getattr(b, f.name)
            assert np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y, f.name
    with pytest.raises(InputError, match="campaign"):
        build_dense(synthetic.make_campaign(ur10, n_targets=3, seed=1).poses, ur10, "field")
