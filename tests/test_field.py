"""The residual field (calib.field) against known truth and against brute-force references."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import check_grad

from calib import calibrate, field, rotations, se3, synthetic
from calib.kinematics import RobotModel


def _known_field(q: np.ndarray) -> np.ndarray:
    """A smooth residual (J, 6): translation up to ~0.5 mm, rotation up to ~0.03 deg, as robots have."""
    t = 0.3 * np.stack([np.sin(q[:, 0] + q[:, 1]), np.cos(q[:, 1] - 0.5 * q[:, 2]), np.sin(q[:, 2])], 1)
    r = np.radians(0.02) * np.stack([np.cos(q[:, 0]), np.sin(q[:, 3] + q[:, 1]), np.cos(q[:, 2])], 1)
    return np.concatenate([t, r], axis=1)


@pytest.fixture(scope="module")
def data() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(7)
    q = rng.uniform(-1.5, 1.5, (400, 6))
    qt = rng.uniform(-1.3, 1.3, (80, 6))
    noise = 0.02
    v = _known_field(q) + np.concatenate([rng.normal(0, noise, (400, 3)), np.zeros((400, 3))], axis=1)
    return q, field.from_vec(v), qt, _known_field(qt)


def test_residuals_of_exact_data_are_the_identity() -> None:
    model = RobotModel.load("ur10")
    c = synthetic.make_dense(model, 40, seed=1, errors=False, noise_mm=0.0)
    R = model.fk(c.poses.q_rad)
    E = field.residuals(R, c.poses.S, c.truth.X, c.truth.Y)
    assert np.abs(E - np.eye(4)).max() < 1e-6
    assert np.allclose(field.from_vec(field.to_vec(E)), E, atol=1e-9)


def test_likelihood_gradient_is_exact() -> None:
    rng = np.random.default_rng(0)
    X, Y = rng.normal(size=(60, 6)), rng.normal(size=(60, 3))
    D0 = ((X[:, None] - X[None]) ** 2).reshape(-1, 6)
    one = np.r_[rng.normal(0, 0.3, 6), 0.1, -1.0]  # one kernel
    two = np.r_[one, -0.5, np.log(0.2)]  # plus the short-scale component
    for th in (one, two):
        for kern in field.KERNELS:
            f = lambda t, k=kern: field._nll(t, D0, Y, k)[0]  # noqa: E731
            g = lambda t, k=kern: field._nll(t, D0, Y, k)[1]  # noqa: E731
            assert check_grad(f, g, th) < 1e-4 * np.linalg.norm(g(th))


def test_profiled_likelihood_is_the_likelihood_at_its_best_signal_variance() -> None:
    """fit_gp's objective, the signal variance profiled out: _nll at the variance that minimises it
    along the overall scale (noise and short-scale variances in proportion), with an exact gradient."""
    rng = np.random.default_rng(1)
    X, Y = rng.normal(size=(60, 6)), rng.normal(0, 3.0, size=(60, 3))
    D0 = ((X[:, None] - X[None]) ** 2).reshape(-1, 6)
    one = np.r_[rng.normal(0, 0.3, 6), -1.5]  # log ell, log noise / s2
    for z in (one, np.r_[one, -0.5, np.log(0.2)]):  # plus log short_var / s2, log short_ratio
        for kern in field.KERNELS:
            f, _ = field._nll_profiled(z, D0, Y, kern)
            th = field._profiled_theta(z, D0, Y, kern)
            assert np.isclose(f, field._nll(th, D0, Y, kern)[0], rtol=1e-12)
            two = len(z) == 9
            var = [6, 7, 8] if two else [6, 7]  # s2, noise and short-scale variance: z's ratios times s2
            assert np.allclose(th[var[1:]] - th[6], z[6 : 6 + len(var) - 1]) and np.allclose(th[9:], z[8:])
            for du in (-0.05, 0.05):  # the overall scale's optimum
                scaled = th.copy()
                scaled[var] += du
                assert field._nll(scaled, D0, Y, kern)[0] > f + 1e-3
            fz = lambda t, k=kern: field._nll_profiled(t, D0, Y, k)[0]  # noqa: E731
            gz = lambda t, k=kern: field._nll_profiled(t, D0, Y, k)[1]  # noqa: E731
            assert check_grad(fz, gz, z) < 1e-4 * np.linalg.norm(gz(z))


def test_gp_recovers_a_known_field_and_its_noise(data) -> None:
    q, E, qt, truth = data
    gp = field.fit(q, E, "gp", k=64, fit_max=300)
    idw = field.fit(q, E, "idw")
    pg, pi = gp.predict(qt), idw.predict(qt)
    err_gp = np.linalg.norm(field.to_vec(pg.E)[:, :3] - truth[:, :3], axis=1)
    err_idw = np.linalg.norm(field.to_vec(pi.E)[:, :3] - truth[:, :3], axis=1)
    amp = np.median(np.linalg.norm(truth[:, :3], axis=1))
    assert np.median(err_gp) < 0.15 * amp and np.median(err_gp) < 0.7 * np.median(err_idw)
    # the fitted noise is the one put in (0.02 mm per component), within a factor of 2
    assert 0.01 < np.sqrt(gp.gp_t.noise_var) < 0.04
    # the predictive sd (noise included) covers the error of a new noisy measurement about 95 % of the time
    rng = np.random.default_rng(3)
    meas = truth[:, :3] + rng.normal(0, 0.02, truth[:, :3].shape)
    e_meas = np.linalg.norm(field.to_vec(pg.E)[:, :3] - meas, axis=1)
    cover = np.mean(e_meas <= np.sqrt(7.81 / 3 * pg.pos_var_mm2))  # chi2(3) 95 %: 7.81 sigma^2
    assert 0.85 <= cover <= 1.0
    ang = se3.relative_angle(pg.E[:, :3, :3], field.from_vec(truth)[:, :3, :3])
    assert np.degrees(np.median(ang)) < 0.005


def test_local_gp_with_every_pose_is_the_exact_gp(data) -> None:
    q, E, qt, _ = data
    f = field.fit(q[:120], E[:120], "gp", k=120, fit_max=120)
    g = f.gp_t
    Xs, xs = q[:120] / g.ell_rad, qt / g.ell_rad
    sq = ((Xs[:, None] - Xs[None]) ** 2).sum(-1)
    sq_s = ((xs[:, None] - Xs[None]) ** 2).sum(-1)

    def cov(u: np.ndarray) -> np.ndarray:  # the two-scale covariance written out
        return (g.signal_var * field.kernel(u, g.kernel)[0]
                + g.short_var * field.kernel(u / g.short_ratio**2, g.kernel)[0])

    K = cov(sq) + g.noise_var * np.eye(120)
    ks = cov(sq_s)
    mu = g.mean + ks @ np.linalg.solve(K, f.v[:, :3] - g.mean)
    var = g.signal_var + g.short_var - np.einsum("mj,jm->m", ks, np.linalg.solve(K, ks.T)) + g.noise_var
    p = f.predict(qt)
    assert np.allclose(p.E[:, :3, 3], mu, atol=1e-9)
    assert np.allclose(p.pos_var_mm2, 3 * var, rtol=1e-7)


def test_idw_is_exact_at_the_poses_averages_on_so3_and_fades_far_away(data) -> None:
    q, E, _, _ = data
    f = field.fit(q, E, "idw")
    p = f.predict(q[:10])
    assert np.allclose(p.E, E[:10], atol=1e-9)
    # two poses, equal distance: translation mean and the geodesic midpoint of the rotations
    E2 = np.stack([se3.from_rotvec([0.0, 0.0, 0.02], [1.0, 0, 0]),
                   se3.from_rotvec([0.0, 0.0, -0.01], [0, 1.0, 0])])
    q2 = np.array([[0.0] * 6, [0.2] + [0.0] * 5])
    f2 = field.ResidualField(q2, field.to_vec(E2), np.eye(3), "idw", 2)
    mid = f2.predict(np.array([[0.1] + [0.0] * 5])).E[0]
    assert np.allclose(mid[:3, 3], [0.5, 0.5, 0.0]) and np.allclose(se3.to_rotvec(mid), [0, 0, 0.005])
    assert np.allclose(mid[:3, :3], rotations.karcher_mean(E2[:, :3, :3]), atol=1e-12)
    far = f.predict(q[:3] + 50.0)
    assert np.abs(far.E - np.eye(4)).max() < 1e-3 and np.all(far.nearest_rad > 100)


def test_leave_one_out_equals_fitting_without_the_pose(data) -> None:
    q, E, _, _ = data
    f = field.fit(q, E, "idw")
    loo = f.predict(q[:5], exclude=np.arange(5))
    for i in range(5):
        keep = np.arange(len(q)) != i
        g = field.ResidualField(q[keep], f.v[keep], f.base_R, "idw", f.k, idw_power=f.idw_power,
                                prior_dist_rad=f.prior_dist_rad)
        assert np.allclose(g.predict(q[i : i + 1]).E[0], loo.E[i], atol=1e-12)


def test_field_of_a_dense_synthetic_cell_beats_the_global_calibration() -> None:
    model = RobotModel.load("ur10")
    c = synthetic.make_dense(model, 500, seed=2)
    R = model.fk(c.poses.q_rad)
    g = calibrate.global_calibration(R[:420], c.poses.S[:420])
    E = field.residuals(R[:420], c.poses.S[:420], g.X, g.Y)
    f = field.fit(c.poses.q_rad[:420], E, "gp", fit_max=250)
    X = g.X @ f.predict(c.poses.q_rad[420:]).E
    # against the truth: the corrected model's prediction of the true end-effector pose
    true_S = c.truth.sensor_pose(c.poses.q_rad[420:])
    pred = se3.inv(g.Y) @ R[420:] @ X
    glob = se3.inv(g.Y) @ R[420:] @ g.X
    e_f = np.linalg.norm(pred[:, :3, 3] - true_S[:, :3, 3], axis=1)
    e_g = np.linalg.norm(glob[:, :3, 3] - true_S[:, :3, 3], axis=1)
    assert np.median(e_f) < 0.5 * np.median(e_g)


def test_periodic_kernel_sees_a_whole_turn_as_the_same_state(data) -> None:
    q, E, qt, truth = data
    f = field.fit(q, E, "gp", periodic=True)
    a = f.predict(qt)
    turned = qt.copy()
    turned[:, 5] += 2 * np.pi  # a whole turn of the wrist: the same arm state
    b = f.predict(turned)
    assert np.allclose(a.E, b.E, atol=1e-9) and np.allclose(a.pos_var_mm2, b.pos_var_mm2)
    err = np.linalg.norm(field.to_vec(a.E)[:, :3] - truth[:, :3], axis=1)
    assert np.median(err) < 0.05  # it still interpolates the known field (0.3 mm amplitude)
    back = field.ResidualField.from_params(f.q_rad, f.v, f.params())
    assert back.periodic and np.allclose(back.predict(qt).E, a.E)
    plain = field.fit(q, E, "gp")
    assert not plain.periodic and not np.allclose(plain.predict(turned).E, a.E, atol=1e-6)


def test_far_from_every_measured_pose_the_field_is_the_arm_trend() -> None:
    """Series B (real UR10), fitted without its 200 loneliest poses: at those of them 40 deg or more
    (Eq. 10) from every fitted pose the field is its prior mean, the arm trend, not a copy of a
    neighbour 40 deg away (the GP's length scales are capped); at the fitted poses it is not."""
    from scipy.spatial import cKDTree

    from collector.data import SERIES_B
    from collector.formats import measurements

    model = RobotModel.load("ur10")
    b = measurements.read_poses(SERIES_B, preset="ipa-ur10")
    q, S = b.q_rad, b.S
    d, _ = cKDTree(q).query(q, k=2, p=1)
    lonely = np.argsort(d[:, 1])[-200:]
    fit_on = np.setdiff1d(np.arange(len(q)), lonely)
    R = model.fk(q)
    g = calibrate.global_calibration(R[fit_on], S[fit_on])
    f = field.fit(q[fit_on], field.residuals(R[fit_on], S[fit_on], g.X, g.Y), "gp", arm=(model, g.X))
    assert f.trend is not None
    rms = np.sqrt(np.mean(f.v**2, axis=0))

    def gp_part(qq: np.ndarray) -> np.ndarray:
        """What the GP adds to the trend, per component, in units of the residual's rms."""
        pr = f.predict(qq)
        assert f.trend is not None
        return np.abs(field.to_vec(np.linalg.inv(field.from_vec(f.trend.mean(qq))) @ pr.E)) / rms

    far = lonely[np.degrees(f.nearest(q[lonely])) >= 40.0]
    assert len(far) >= 50
    part = gp_part(q[far]).max(axis=1)  # the largest component of each pose (uncapped: 0.21, 0.78)
    assert np.median(part) < 0.02 and np.quantile(part, 0.9) < 0.2
    assert np.median(gp_part(q[fit_on[:200]]).max(axis=1)) > 0.2  # among the data the GP does work


def test_the_fit_runs_blas_on_one_thread_and_gives_the_count_back(data, monkeypatch) -> None:
    """The fit's own threads (trend folds, the two GP fits) each see one BLAS thread, whatever the
    process had, and the process gets its count back (calib.blas)."""
    from threadpoolctl import threadpool_info, threadpool_limits

    def blas_threads() -> list[int]:
        return [int(p["num_threads"]) for p in threadpool_info() if p["user_api"] == "blas"]

    if not blas_threads():
        pytest.skip("no BLAS that threadpoolctl can control")
    seen: list[list[int]] = []
    fit_gp = field.fit_gp

    def spy(*a, **k):  # noqa: ANN002, ANN003, ANN202 - a pass-through
        seen.append(blas_threads())
        return fit_gp(*a, **k)

    monkeypatch.setattr(field, "fit_gp", spy)
    q, E, _, _ = data
    with threadpool_limits(limits=2, user_api="blas"):  # a multi-threaded BLAS, as a 2-core machine has
        field.fit(q[:60], E[:60], "gp", fit_max=60)
        after = blas_threads()
    assert len(seen) == 2 and all(n == 1 for s in seen for n in s)
    assert after == [2] * len(after)


def test_region_radii_of_folds_are_each_folds_own() -> None:
    """region_radii, from one neighbour search of all poses, is region_radius of each fold's poses
    alone: folds leaving out a block (its edge poses lose neighbours), most of a tight cluster (the
    rest of it must be searched again), a random half, a tiny fold."""
    rng = np.random.default_rng(3)
    q = np.concatenate([rng.uniform(-1.5, 1.5, (300, 6)), rng.normal(0.5, 0.01, (40, 6))])
    keeps = [np.flatnonzero(q[:, 0] > 0), np.flatnonzero(np.abs(q[:, 1]) > 0.3), np.arange(305),
             np.sort(rng.choice(340, 170, replace=False)), np.arange(3), np.arange(1)]
    assert field.region_radii(q, keeps) == [field.region_radius(q[k]) for k in keeps]
    # the shared neighbour search is the plain one, and nobody can change it
    from scipy.spatial import cKDTree

    d, i = field.knn_l1(q, 16)
    d0, i0 = cKDTree(q).query(q, k=16, p=1)
    assert np.array_equal(d, d0) and np.array_equal(i, i0) and not d.flags.writeable
    assert np.array_equal(calibrate.neighbours(q, np.arange(len(q)), 16, exclude_self=False), i0)


def test_predict_without_a_group_is_the_field_refitted_on_the_others() -> None:
    """The far cross-validation's predictions: at each left-out group's poses, the field over the other
    poses only, its trend refitted on them (statistics summed directly here, not subtracted) and the
    hyper-parameters kept."""
    import dataclasses

    from calib import arm_trend

    model = RobotModel.load("ur10")
    d = synthetic.make_dense(model, 300, seed=2)
    q, S = d.poses.q_rad, d.poses.S
    R = model.fk(q)
    g = calibrate.global_calibration(R, S)
    E = field.residuals(R, S, g.X, g.Y)
    f = field.fit(q, E, "gp", arm=(model, g.X))
    t = f.trend
    assert t is not None and t.H_fit is not None and t.w_fit is not None
    out = [np.flatnonzero(q[:, 0] < np.quantile(q[:, 0], 0.2)),
           np.flatnonzero(q[:, 1] > np.quantile(q[:, 1], 0.8))]
    keep = [np.setdiff1d(np.arange(len(q)), m) for m in out]
    idx = np.concatenate([m[:12] for m in out])
    group = np.repeat([0, 1], 12)
    pr = field.predict_without(f, E, keep, idx, group)
    for k, kp in enumerate(keep):
        st = arm_trend.stats(t.H_fit[kp], field.to_vec(E[kp]), t.w_fit)
        tk = arm_trend.solve(st, t.w_fit, model, g.X, t.harmonics, like=t)
        ref = field.with_data(dataclasses.replace(f, trend=tk), q[kp], E[kp]).predict(q[idx[group == k]])
        sel = group == k
        assert np.allclose(pr.E[sel], ref.E, rtol=0, atol=1e-9)
        assert np.allclose(pr.pos_var_mm2[sel], ref.pos_var_mm2, rtol=1e-6)
        assert np.allclose(pr.rot_var_rad2[sel], ref.rot_var_rad2, rtol=1e-6)
        assert np.array_equal(pr.nearest_rad[sel], ref.nearest_rad)  # to the other poses
