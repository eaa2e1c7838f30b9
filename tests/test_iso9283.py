"""calib.iso9283 against a direct, loop-based reading of ISO 9283's formulas and handmade known answers."""

from __future__ import annotations

import math
import statistics

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib import iso9283, se3


def _reference(T_cmd: np.ndarray, T_att: np.ndarray) -> list[dict]:
    """ISO 9283 Sects. 7.2.1-7.2.2 written out pose by pose, cycle by cycle, with scipy Rotation objects."""
    out = []
    for i in range(len(T_cmd)):
        cycles = [T for T in T_att[i] if np.isfinite(T).all()]
        n = len(cycles)
        xc, yc, zc = T_cmd[i][:3, 3]
        xs = [T[0, 3] for T in cycles]
        ys = [T[1, 3] for T in cycles]
        zs = [T[2, 3] for T in cycles]
        xb, yb, zb = sum(xs) / n, sum(ys) / n, sum(zs) / n
        Rc = Rotation.from_matrix(T_cmd[i][:3, :3])
        angles = [(Rotation.from_matrix(T[:3, :3]) * Rc.inv()).as_rotvec() for T in cycles]
        a = [v[0] for v in angles]
        b = [v[1] for v in angles]
        c = [v[2] for v in angles]
        ls = [math.sqrt((x - xb) ** 2 + (y - yb) ** 2 + (z - zb) ** 2)
              for x, y, z in zip(xs, ys, zs, strict=True)]
        lb = sum(ls) / n
        r = {"AP_P": math.sqrt((xb - xc) ** 2 + (yb - yc) ** 2 + (zb - zc) ** 2),
             "AP_x": xb - xc, "AP_y": yb - yc, "AP_z": zb - zc,
             "AP_a": sum(a) / n, "AP_b": sum(b) / n, "AP_c": sum(c) / n, "n": n}
        if n > 1:
            S_l = math.sqrt(sum((v - lb) ** 2 for v in ls) / (n - 1))
            r.update(RP_l=lb + 3 * S_l, RP_a=3 * statistics.stdev(a), RP_b=3 * statistics.stdev(b),
                     RP_c=3 * statistics.stdev(c))
        out.append(r)
    return out


def _random(rng: np.random.Generator, P: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    T_cmd = se3.make(Rotation.random(P, random_state=rng.integers(1 << 30)).as_matrix(),
                     rng.uniform(-800, 800, (P, 3)))
    dev = se3.from_rotvec(rng.normal(scale=0.01, size=(P, n, 3)) + rng.normal(scale=0.005, size=(P, 1, 3)),
                          rng.normal(scale=0.3, size=(P, n, 3)) + rng.normal(scale=1.0, size=(P, 1, 3)))
    T_att = se3.make(dev[..., :3, :3] @ T_cmd[:, None, :3, :3], T_cmd[:, None, :3, 3] + dev[..., :3, 3])
    return T_cmd, T_att


def _check(st: iso9283.PoseStatistics, ref: list[dict]) -> None:
    for i, r in enumerate(ref):
        assert st.cycles[i] == r["n"]
        assert st.AP_P_mm[i] == pytest.approx(r["AP_P"], abs=1e-9)
        assert st.AP_xyz_mm[i] == pytest.approx([r["AP_x"], r["AP_y"], r["AP_z"]], abs=1e-9)
        assert st.AP_abc_rad[i] == pytest.approx([r["AP_a"], r["AP_b"], r["AP_c"]], abs=1e-12)
        if r["n"] > 1:
            assert st.RP_l_mm[i] == pytest.approx(r["RP_l"], abs=1e-9)
            assert st.RP_abc_rad[i] == pytest.approx([r["RP_a"], r["RP_b"], r["RP_c"]], abs=1e-12)
        else:
            assert np.isnan(st.RP_l_mm[i]) and np.isnan(st.RP_abc_rad[i]).all()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_a_loop_over_the_standards_formulas(seed: int) -> None:
    rng = np.random.default_rng(seed)
    T_cmd, T_att = _random(rng, 5, 30)
    _check(iso9283.pose_statistics(T_cmd, T_att), _reference(T_cmd, T_att))


def test_missing_cycles_are_left_out_and_one_cycle_has_no_repeatability() -> None:
    rng = np.random.default_rng(3)
    T_cmd, T_att = _random(rng, 4, 6)
    T_att[0, [1, 4]] = np.nan
    T_att[2, 1:] = np.nan  # one cycle left: accuracy only
    st = iso9283.pose_statistics(T_cmd, T_att)
    assert list(st.cycles) == [4, 6, 1, 6]
    _check(st, _reference(T_cmd, T_att))
    d = st.to_dict()["poses"][2]
    assert d["RP_l_mm"] is None and d["RP_a_deg"] is None and d["AP_P_mm"] is not None
    T_att[1] = np.nan
    with pytest.raises(ValueError, match="pose 2 has no attained cycle"):
        iso9283.pose_statistics(T_cmd, T_att)


def test_handmade_known_answers() -> None:
    """Two poses, known by hand: symmetric scatter about the commanded point, and a steady offset."""
    theta = np.radians(0.01)
    T_cmd = se3.make(np.broadcast_to(np.eye(3), (2, 3, 3)), [[100.0, 0, 0], [0, 200.0, 0]])
    att = np.zeros((2, 4, 4, 4))
    # pose 1: attained at ±1 mm along x and ±1 mm along y (4 cycles): mean on target, every l = 1, S_l = 0
    for j, d in enumerate([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]]):
        att[0, j] = se3.make(np.eye(3), np.array([100.0, 0, 0]) + d)
    # pose 2: 3 mm along z each time, turned about x by theta, 3 theta, theta, 3 theta
    for j, k in enumerate([1, 3, 1, 3]):
        att[1, j] = se3.make(Rotation.from_rotvec([k * theta, 0, 0]).as_matrix(), [0, 200.0, 3.0])
    st = iso9283.pose_statistics(T_cmd, att)
    assert st.AP_P_mm == pytest.approx([0.0, 3.0], abs=1e-12)
    assert st.AP_xyz_mm[1] == pytest.approx([0, 0, 3.0], abs=1e-12)
    assert st.RP_l_mm == pytest.approx([1.0, 0.0], abs=1e-12)
    assert st.AP_abc_rad[1] == pytest.approx([2 * theta, 0, 0], abs=1e-15)
    # deviations ±theta about the mean, n = 4: S_a = sqrt(4 theta² / 3)
    assert st.RP_abc_rad[1] == pytest.approx([3 * math.sqrt(4 / 3) * theta, 0, 0], abs=1e-15)
    assert st.AP_abc_rad[0] == pytest.approx([0, 0, 0], abs=1e-15)


def test_small_deviations_are_the_standards_euler_angle_differences() -> None:
    """About a commanded identity the deviation angles equal differences of roll-pitch-yaw angles to
    first order (the standard's a, b, c about the base x, y, z)."""
    rng = np.random.default_rng(4)
    w = rng.normal(scale=1e-4, size=(50, 3))
    R = Rotation.from_rotvec(w).as_matrix()
    d = iso9283.orientation_deviation(R, np.eye(3))
    rpy = Rotation.from_matrix(R).as_euler("xyz")
    assert np.abs(d - rpy).max() < 1e-7 and np.abs(d).max() > 1e-4


def test_cube_poses_follow_the_standard() -> None:
    c, L = np.array([500.0, -200.0, 800.0]), 400.0
    corners = iso9283.cube_corners(c, L)
    assert np.abs(corners - c).max() == pytest.approx(L / 2) and len(np.unique(corners, axis=0)) == 8
    for plane, idx in iso9283.DIAGONAL_PLANES.items():
        P = iso9283.cube_positions(c, L, plane)
        C = corners[list(idx)]
        assert P[0] == pytest.approx(c)
        diag = L * math.sqrt(3)  # the plane's diagonals are space diagonals of the cube
        for k in range(4):
            opposite = 2 * c - C[k]
            assert np.linalg.norm(P[k + 1] - C[k]) == pytest.approx(0.1 * diag)
            assert np.linalg.norm(np.cross(P[k + 1] - C[k], opposite - C[k])) < 1e-9  # on the diagonal
            assert any(np.allclose(opposite, C[m]) for m in range(4))  # the diagonal is the plane's
        normal = np.cross(C[1] - C[0], C[3] - C[0])
        assert np.abs((P - C[0]) @ normal).max() < 1e-6  # all five in the diagonal plane
        # the plane holds two opposite edges of the cube: C[0]-C[1] and C[2]-C[3] are edges of length L
        assert np.linalg.norm(C[1] - C[0]) == pytest.approx(L)
        assert np.linalg.norm(C[3] - C[2]) == pytest.approx(L)
        assert np.linalg.norm(C[2] - C[1]) == pytest.approx(L * math.sqrt(2))
    R = Rotation.from_euler("x", 180, degrees=True).as_matrix()
    T = iso9283.cube_poses(c, L, R)
    assert T.shape == (5, 4, 4) and np.allclose(T[:, :3, :3], R)
    with pytest.raises(ValueError, match="diagonal plane"):
        iso9283.cube_positions(c, L, "C1-C3")
    with pytest.raises(ValueError, match="positive"):
        iso9283.cube_positions(c, 0.0)


def test_cycle_sequence_approaches_each_pose_from_the_same_one() -> None:
    seq = iso9283.cycle_sequence(3)
    assert list(seq[:5]) == [0, 4, 3, 2, 1] and len(seq) == 15
    prev = {}
    for a, b in zip(seq[:-1], seq[1:], strict=True):
        assert prev.setdefault(b, a) == a  # every pose always reached from one and the same pose
