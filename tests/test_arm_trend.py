"""The residual field's arm trend (calib.arm_trend) against finite differences, known truth and a refit."""

from __future__ import annotations

import copy
from concurrent.futures import Future

import numpy as np
import pytest

from calib import arm_trend, calibrate, correctors, se3, synthetic, true_arm
from calib import field as fld
from calib import table as tbl
from calib.kinematics import RobotModel
from calib.true_arm import gravity_torque_nm


@pytest.fixture(scope="module")
def ur10() -> RobotModel:
    return RobotModel.load("ur10")


def test_basis_is_the_derivative_of_the_residual(ur10: RobotModel, monkeypatch: pytest.MonkeyPatch) -> None:
    """Placement twists, joint columns and gravity columns (any mount) equal finite differences of the
    model and the simulator's gravity torques."""
    rng = np.random.default_rng(0)
    q = rng.uniform(-2.5, 2.5, (30, 6))
    X0 = se3.from_rotvec(rng.normal(size=3) * 0.5, rng.normal(size=3) * 100)
    H = arm_trend.basis(ur10, q, X0)
    assert H.shape == (30, 6, arm_trend.n_params(6))
    eps = 1e-6
    T0inv = se3.inv(ur10.fk(q) @ X0)
    for k in (0, 3, 6):  # base, a middle and the flange placement
        for c in range(6):
            err = np.zeros((7, 6))
            err[k, c] = eps
            num = fld.to_vec(T0inv @ ur10.perturbed(np.zeros(6), err).fk(q) @ X0) / eps
            assert np.abs(H[..., 6 * k + c] - num).max() < 1e-5 * (1 + np.abs(num).max())
    pairs = [(i, l) for i in range(6) for l in range(i, 6)]
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = eps
        jcol = fld.to_vec(T0inv @ ur10.fk(q + dq) @ X0) / eps
        h0 = 42 + 3 * 21 + i * 2 * arm_trend.HARMONICS
        for m in (1, 3, arm_trend.HARMONICS):  # sin(m q_i), cos(m q_i) times the joint column
            for k, f in ((0, np.sin), (1, np.cos)):
                want = jcol * f(m * q[:, i])[:, None]
                assert np.abs(H[..., h0 + 2 * (m - 1) + k] - want).max() < 1e-4 * (1 + np.abs(jcol).max())
        for link in (i, 5):
            masses = np.zeros(6)
            masses[link] = 1.0 / 9.81
            tau = gravity_torque_nm(ur10, q, masses)[:, i]  # gravity along base -z
            col = H[..., 42 + pairs.index((i, link))]
            assert np.abs(col - jcol * tau[:, None]).max() < 1e-4 * (1 + np.abs(jcol * tau[:, None]).max())
            # a wall mount: gravity along base -x (then -y), the simulator's torque with its gravity turned
            for d, g_base in ((1, [-9.81, 0.0, 0.0]), (2, [0.0, -9.81, 0.0])):
                monkeypatch.setattr(true_arm, "GRAVITY_M_S2", np.array(g_base))
                tau = gravity_torque_nm(ur10, q, masses)[:, i]
                want = jcol * tau[:, None]
                col = H[..., 42 + 21 * d + pairs.index((i, link))]
                assert np.abs(col - want).max() < 1e-4 * (1 + np.abs(want).max())
            monkeypatch.undo()


@pytest.mark.parametrize("gravity", [[0.0, 0.0, -9.81], [-9.81, 0.0, 0.0]], ids=["upright", "wall"])
def test_trend_recovers_a_true_arm_far_from_its_data(ur10: RobotModel, gravity: list[float],
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """Hidden placement errors and gravity compliance of the simulated arm, exact data, mounted upright or
    on a wall: fitted on one half of the joint space, the trend predicts the residual on the other half."""
    monkeypatch.setattr(true_arm, "GRAVITY_M_S2", np.array(gravity))
    d = synthetic.make_dense(ur10, 600, seed=4, noise_mm=0.0, repeatability_rad=0.0,
                             compliance_rad_per_nm=2e-5)
    q, S = d.poses.q_rad, d.poses.S
    R = ur10.fk(q)
    g = calibrate.global_calibration(R, S)
    v = fld.to_vec(fld.residuals(R, S, g.X, g.Y))
    fit_on, test = q[:, 0] < np.median(q[:, 0]), q[:, 0] >= np.median(q[:, 0])
    t = arm_trend.fit(ur10, q[fit_on], v[fit_on], g.X)
    left = v[test] - t.mean(q[test])
    rms = lambda a: np.sqrt(np.mean(a**2))  # noqa: E731
    assert rms(v[test, :3]) > 0.3  # mm: there is something to explain
    assert rms(left[:, :3]) < 0.05 * rms(v[test, :3]) and rms(left[:, 3:]) < 0.05 * rms(v[test, 3:])
    # its variance is small where it is sure and is a variance (non-negative)
    var = t.var(q[test])
    assert (var >= -1e-18).all() and np.sqrt(var[:, :3].sum(1)).max() < 0.2


def test_fold_refit_equals_fitting_without_the_fold(ur10: RobotModel) -> None:
    """cross-validation's trend (the fit's statistics minus a fold's) is the trend fitted without it."""
    d = synthetic.make_dense(ur10, 300, seed=2)
    q, S = d.poses.q_rad, d.poses.S
    R = ur10.fk(q)
    g = calibrate.global_calibration(R, S)
    v = fld.to_vec(fld.residuals(R, S, g.X, g.Y))
    H = arm_trend.basis(ur10, q, g.X)
    w = arm_trend.weights(v)
    fold = np.arange(0, 300, 7)
    keep = np.setdiff1d(np.arange(300), fold)
    sub = arm_trend.solve(arm_trend.stats(H, v, w) - arm_trend.stats(H[fold], v[fold], w), w, ur10, g.X)
    ref = arm_trend.solve(arm_trend.stats(H[keep], v[keep], w), w, ur10, g.X)
    assert sub.lambda_rel == ref.lambda_rel
    assert np.allclose(sub.mean(q, H), ref.mean(q, H), atol=1e-9)


def test_cross_validation_never_sees_the_pose_it_predicts(ur10: RobotModel) -> None:
    """A pose measured 2 mm off: the field fitted with it reproduces much of it at its own joints, its
    cross-validated prediction (trend refitted without the pose's fold, GP leaving it out) does not."""
    d = synthetic.make_dense(ur10, 300, seed=3)
    q, S = d.poses.q_rad, d.poses.S.copy()
    S[17, :3, 3] += 2.0
    R = ur10.fk(q)
    g = calibrate.global_calibration(R, S)
    E = fld.residuals(R, S, g.X, g.Y)
    f = fld.fit(q, E, "gp", arm=(ur10, g.X), fit_max=150)
    assert f.trend is not None
    own = fld.to_vec(f.predict(q[[17]]).E)[0, :3]
    cv = fld.cv_predict(f, E, np.array([5, 17, 40]))
    meas = fld.to_vec(E[17])[:3]
    assert np.linalg.norm(cv.E[1, :3, 3] - meas) > 1.5  # the outlier is not predicted from itself
    assert np.linalg.norm(own - meas) < np.linalg.norm(cv.E[1, :3, 3] - meas)


@pytest.fixture(scope="module")
def trend_table(ur10: RobotModel) -> tbl.CalibrationTable:
    c = synthetic.make_campaign(ur10, n_targets=6, seed=5)
    tab = calibrate.build_table(c.poses, ur10, c.plate)
    return correctors.attach(tab, c.poses, ur10, "field")


def test_a_trend_table_needs_the_robot_and_consistent_arrays(trend_table, ur10: RobotModel) -> None:
    tab = trend_table
    h = tab.correctors["field"]["gp"]["trend"]["harmonics"]  # the order the group cross-validation chose
    assert tab.correctors["field"]["gp"]["trend"]["n_params"] == arm_trend.n_params(6, h)
    doc = tab.to_json()
    back = tbl.CalibrationTable.from_json(copy.deepcopy(doc), "t.json")
    with pytest.raises(ValueError, match="robot model is needed"):
        correctors.state_of(back)
    assert correctors.state_of(back, ur10).field_gp.trend is not None
    bad = copy.deepcopy(doc)
    bad["correctors"]["field"]["gp"]["trend"]["n_params"] = 12
    want = rf"trend\.n_params must be {arm_trend.n_params(6, h)} for 6 joints and {h} harmonics"
    with pytest.raises(ValueError, match=want):
        tbl.CalibrationTable.from_json(bad, "t.json")
    bad = copy.deepcopy(doc)
    bad["inline_arrays"]["field_trend_cov"][0][1] += 1.0
    with pytest.raises(ValueError, match="field_trend_cov must be symmetric"):
        tbl.CalibrationTable.from_json(bad, "t.json")
    bad = copy.deepcopy(doc)
    del bad["inline_arrays"]["field_trend_beta"]
    with pytest.raises(ValueError, match="field_trend_beta"):
        tbl.CalibrationTable.from_json(bad, "t.json")


def test_few_poses_never_make_an_interpolating_trend(ur10: RobotModel) -> None:
    """8 poses are 48 numbers for 153 columns: GCV alone would pick no ridge and fit them exactly (0/0);
    the trend keeps half the degrees of freedom for the noise, so it neither interpolates nor explodes."""
    d = synthetic.make_dense(ur10, 8, seed=1)
    q, S = d.poses.q_rad, d.poses.S
    R = ur10.fk(q)
    g = calibrate.global_calibration(R, S)
    v = fld.to_vec(fld.residuals(R, S, g.X, g.Y))
    t = arm_trend.fit(ur10, q, v, g.X)
    left = v - t.mean(q)
    assert np.sqrt(np.mean(left[:, :3] ** 2)) > 0.05 * np.sqrt(np.mean(v[:, :3] ** 2))
    far = synthetic.make_dense(ur10, 50, seed=2).poses.q_rad
    assert np.abs(t.mean(far)[:, :3]).max() < 20 * np.abs(v[:, :3]).max()


def _with_gear_errors(model: RobotModel, q: np.ndarray, S: np.ndarray, seed: int
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Residuals of a simulated arm plus gear errors of 12 and 20 cycles per turn in joints 0 and 3
    (0.02 deg: ~0.17 mm rms at the flange, what series B's UR10 shows): (v, X_0, the gear errors'
    coefficients in the trend's basis, R)."""
    R = model.fk(q)
    g = calibrate.global_calibration(R, S)
    rng = np.random.default_rng(seed)
    amp = np.zeros((6, arm_trend.HARMONICS, 2))
    amp[0, 11], amp[3, 19] = rng.choice([-1.0, 1.0], (2, 2)) * np.radians(0.02)
    coef = np.zeros(arm_trend.n_params(6))
    coef[42 + 3 * 21:] = amp.ravel()
    v = fld.to_vec(fld.residuals(R, S, g.X, g.Y)) + arm_trend.basis(model, q, g.X) @ coef
    return v, g.X, coef, R


def test_group_cv_picks_high_orders_on_dense_data_with_gear_errors(ur10: RobotModel) -> None:
    """1,200 spread poses of a simulated arm with gear errors at 12 and 20 cycles per turn: the order the
    spatial-block cross-validation keeps reaches them, and the trend predicts new poses better than with
    the old default of 4 harmonics."""
    d = synthetic.make_dense(ur10, 1400, seed=6)
    q, S = d.poses.q_rad, d.poses.S
    v, X0, coef, _ = _with_gear_errors(ur10, q, S, seed=1)
    fit_on, new = np.arange(1200), np.arange(1200, 1400)
    t = arm_trend.fit(ur10, q[fit_on], v[fit_on], X0)
    assert t.selection == "group-cv" and t.n_groups >= 6
    assert t.harmonics_used >= 20
    low = arm_trend.fit(ur10, q[fit_on], v[fit_on], X0, harmonics=4)
    assert low.harmonics_used == 4 and low.selection == "fixed"
    err = lambda tr: np.median(np.linalg.norm((v[new] - tr.mean(q[new]))[:, :3], axis=1))  # noqa: E731
    assert err(t) < 0.6 * err(low)


def test_group_cv_picks_a_low_order_on_a_sparse_campaign(ur10: RobotModel) -> None:
    """8 targets x 17 poses (fiducials within a few degrees) with the same gear errors: leaving whole
    targets out shows that the fiducials cannot pin 12-20 cycles per turn, so the order stays low and
    the trend between targets is better than with every harmonic the basis has."""
    c = synthetic.make_campaign(ur10, n_targets=8, seed=3)
    q, S = c.poses.q_rad, c.poses.S
    v, X0, coef, _ = _with_gear_errors(ur10, q, S, seed=1)
    groups = arm_trend.groups_of(q)
    for k in np.unique(c.poses.target):  # every target's fiducials in one group, 8 groups
        assert len(np.unique(groups[c.poses.target == k])) == 1
    assert groups.max() + 1 == 8
    t = arm_trend.fit(ur10, q, v, X0)
    assert t.selection == "group-cv" and t.harmonics_used <= 4
    ti = np.flatnonzero(c.poses.is_target_pose)
    _, between = synthetic.probe_joints(q[ti])
    R_b = ur10.fk(between)
    v_b = fld.to_vec(fld.residuals(R_b, c.truth.sensor_pose(between), *_global(ur10, q, S))) + \
        arm_trend.basis(ur10, between, X0) @ coef
    high = arm_trend.fit(ur10, q, v, X0, harmonics=32)
    err = lambda tr: np.median(np.linalg.norm((v_b - tr.mean(between))[:, :3], axis=1))  # noqa: E731
    assert err(t) < err(high)


def _global(model: RobotModel, q: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    g = calibrate.global_calibration(model.fk(q), S)
    return g.X, g.Y


def test_a_whole_turn_is_the_same_state_for_the_groups(ur10: RobotModel) -> None:
    """Groups are built on (sin q, cos q): the same poses with a joint turned by 2 pi fall in the same
    groups, and a pose and its repeat are never split."""
    d = synthetic.make_dense(ur10, 300, seed=2)
    q = np.concatenate([d.poses.q_rad, d.poses.q_rad[:50] + 1e-5])  # 50 repeats
    g = arm_trend.groups_of(q)
    turned = q.copy()
    turned[::2, 0] += 2 * np.pi
    assert np.array_equal(arm_trend.groups_of(turned), g)
    assert np.array_equal(g[:50], g[300:])


def test_the_fit_does_not_depend_on_its_threads(ur10: RobotModel, monkeypatch: pytest.MonkeyPatch) -> None:
    """The cross-validation's eigendecompositions, group statistics and basis chunks run in THREADS
    threads: one thread or three (uneven chunks of poses), the same model, ridge and coefficients, bit
    for bit (the choice on a subsample, then the fit on all: both paths)."""
    c = synthetic.make_dense(ur10, 500, seed=4)
    q = c.poses.q_rad
    tab = calibrate.build_dense_table(c.poses, ur10, N=16)
    v = fld.to_vec(fld.residuals(ur10.fk(q), c.poses.S, tab.X0, tab.Y0))
    monkeypatch.setattr(arm_trend, "SELECT_MAX", 400)
    fits = []
    for threads in (1, 3):
        monkeypatch.setattr(arm_trend, "THREADS", threads)
        fits.append(arm_trend.fit(ur10, q, v, tab.X0))
    a, b = fits
    assert a.params() == b.params() and a.n_groups == 8
    assert np.array_equal(a.beta, b.beta) and np.array_equal(a.cov, b.cov)
    assert a.H_fit is not None and b.H_fit is not None and np.array_equal(a.H_fit, b.H_fit)


def test_the_trend_is_uncertain_in_a_joint_range_never_measured(ur10: RobotModel) -> None:
    """Fitted where the wrist's last joint stayed within its middle 40 % (a gear error of 8 cycles per turn
    in it), the trend's own variance covers its error at wrist angles 20 deg and more beyond every measured
    one: the ridge's prior says how little the data pin there (the sampling covariance called the trend
    sure there and held for half of such poses)."""
    d = synthetic.make_dense(ur10, 1400, seed=6)
    q, S = d.poses.q_rad, d.poses.S
    R = ur10.fk(q)
    g = calibrate.global_calibration(R, S)
    amp = np.zeros((6, arm_trend.HARMONICS, 2))
    amp[5, 7] = np.radians(0.02) * np.array([1.0, -1.0])
    coef = np.zeros(arm_trend.n_params(6))
    coef[42 + 3 * 21:] = amp.ravel()
    v = fld.to_vec(fld.residuals(R, S, g.X, g.Y)) + arm_trend.basis(ur10, q, g.X) @ coef
    w = q[:, 5]
    lo, hi = np.quantile(w, [0.3, 0.7])
    inside = (w > lo) & (w < hi)
    t = arm_trend.fit(ur10, q[inside], v[inside], g.X)
    beyond = ~inside & (np.minimum(np.abs(w - lo), np.abs(w - hi)) > np.radians(20.0))
    err = np.linalg.norm((v[beyond] - t.mean(q[beyond]))[:, 3:], axis=1)
    sd = np.sqrt(t.var(q[beyond])[:, 3:].sum(axis=1))
    assert beyond.sum() > 300 and np.mean(err <= 2.8 * sd) > 0.9
    sd_in = np.sqrt(t.var(q[inside])[:, 3:].sum(axis=1))
    assert np.median(sd) > 3 * np.median(sd_in)


def test_fold_scores_by_tridiagonal_solves_equal_those_by_eigendecomposition() -> None:
    """Each left-out group's squared error at every ridge of the grid, from one tridiagonalisation and a
    tridiagonal solve per ridge, equals that from the downdated matrix's eigendecomposition (eigenvalues
    clamped to 0), with an exact null direction (two proportional columns) and columns of very different
    scales; a matrix whose shifted tridiagonal form is indefinite has no tridiagonal solution (the fold
    then falls back on the eigendecomposition)."""
    rng = np.random.default_rng(3)
    J, P = 400, 40
    A = rng.normal(size=(J, P)) * np.logspace(0, 2, P)
    A[:, 5] = 2.0 * A[:, 7]
    b = A @ rng.normal(size=P) * 0.01 + rng.normal(size=J)
    grp = rng.integers(0, 5, J)

    def stats_of(rows: np.ndarray) -> arm_trend.Stats:
        return arm_trend.Stats(A[rows].T @ A[rows], A[rows].T @ b[rows], float(b[rows] @ b[rows]), len(rows))

    folds = [stats_of(np.flatnonzero(grp == k)) for k in range(5)]
    s = sum(folds[1:], folds[0])
    cols, c = np.arange(P), arm_trend._norms(s.G)
    spectrum: Future[np.ndarray] = Future()
    spectrum.set_result(arm_trend._spectrum(s.G, c))
    lam = arm_trend._ridges(spectrum.result(), arm_trend.LAMBDAS_REL)
    for f in folds:
        got = arm_trend._fold_sse(s, f, cols, s.G, c, np.outer(c, c), spectrum, arm_trend.LAMBDAS_REL)
        B = arm_trend._Eig.of(s.G - f.G, s.r - f.r, c).betas(lam)
        want = f.bb - 2.0 * B @ f.r + np.einsum("lp,lp->l", B @ f.G, B)
        assert got.shape == (len(lam),) and np.all(np.isfinite(got))
        assert np.allclose(got, want, rtol=1e-9, atol=0.0)
    M = np.diag([1.0, -1.0, 2.0]) + 0.1
    tri = arm_trend._Tridiagonal.of(M.copy())
    assert tri is not None and tri.betas(np.ones(3), np.array([0.0, 1e-9])) is None
    x = tri.betas(np.ones(3), np.array([3.0]))
    assert x is not None and np.allclose(x[0], np.linalg.solve(M + 3.0 * np.eye(3), np.ones(3)), rtol=1e-12)
