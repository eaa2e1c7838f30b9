"""All IK solutions against FK, the held joint of the LWR, and the paper's Sect. 4.3 result: fiducials in
another arm configuration spoil the local calibration, fiducials in the target's configuration do not."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calib import simulate
from calib.kinematics import RobotModel
from collector.cli import main
from collector.services import studies


def test_all_ik_solutions_reach_the_pose_and_are_distinct() -> None:
    m = RobotModel.load("ur10")
    rng = np.random.default_rng(0)
    q = rng.uniform(-np.pi, np.pi, (8, 6))
    T = m.fk(q)
    s = simulate.all_ik(m, T)
    assert s.count.max() == 8 and np.all(s.count <= 8)  # a six-joint UR: up to eight configurations
    for k in range(len(T)):
        qs = s.q[k, : s.count[k]]
        assert np.abs(m.fk(qs)[:, :3, 3] - T[k, :3, 3]).max() < 1e-5  # mm
        assert np.abs(m.fk(qs)[:, :3, :3] - T[k, :3, :3]).max() < 1e-9
        d = np.abs(simulate.wrap(qs[:, None] - qs[None])).max(-1) + np.eye(len(qs)) * 10
        assert d.min() > 1e-3  # distinct configurations
        # the joints the pose came from are among the solutions
        assert np.abs(simulate.wrap(qs - q[k])).max(-1).min() < 1e-6
        assert np.isnan(s.q[k, s.count[k]:]).all()


def test_lwr_with_joint_3_held_is_a_six_joint_chain() -> None:
    m = RobotModel.load("kuka-lwr4p")
    r = simulate.fix_joints(m, (2,))
    assert r.n_joints == 6
    rng = np.random.default_rng(1)
    q6 = rng.uniform(-1.5, 1.5, (5, 6))
    q7 = simulate.expand(q6, (2,), 7)
    assert np.all(q7[:, 2] == 0)
    assert np.allclose(r.fk(q6), m.fk(q7), atol=1e-9)
    s = simulate.all_ik(r, r.fk(q6))
    assert np.all(s.count >= 2) and np.all(s.count <= 8)
    for k in range(5):
        qs = s.q[k, : s.count[k]]
        assert np.allclose(m.fk(simulate.expand(qs, (2,), 7)), m.fk(q7[k]), atol=1e-5)


@pytest.fixture(scope="module")
def section43():
    return studies.simulate_section43(targets=[0, 1, 2], seed=0)


def test_scenario_2_well_below_scenario_1(section43) -> None:
    res = section43
    assert res["robot"] == "kuka-lwr4p" and res["fixed_joints"] == [3]
    assert res["offset_deg"] == pytest.approx([0.02, -0.016, 0.0, 0.015, 0.012, -0.17, 0.018])
    for r in res["targets"]:
        assert r["n_fiducials_other_configuration"] > 0
        # the paper's Fig. 14: in the target's configuration, Delta theta is the pattern's 16 deg ...
        assert r["s2_delta_theta_deg"] == pytest.approx(16.0, abs=1e-6)
        assert r["s1_delta_theta_deg"] > 40.0
        # ... and the local calibration's errors are smaller at every target, far smaller in the median
        assert r["s2_p_mm"] < r["s1_p_mm"] / 2
        assert r["s2_eta_deg"] < r["s1_eta_deg"] / 2
    assert res["s2_p_median_mm"] < res["s1_p_median_mm"] / 3
    assert res["s2_eta_median_deg"] < res["s1_eta_median_deg"] / 5


def test_no_offset_no_error() -> None:
    """Without the perturbation o the robot model is the truth: both scenarios are exact."""
    res = studies.simulate_section43(targets=[0], offset_deg=[0.0] * 7)
    r = res["targets"][0]
    assert r["s1_p_mm"] < 1e-6 and r["s2_p_mm"] < 1e-6 and r["s1_eta_deg"] < 1e-7


def test_cli_simulate(tmp_path, capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--robot", "ur10", "--targets", "1", "--json", "-o", str(tmp_path)])
    out = capsys.readouterr()
    assert exc.value.code in (0, None), out.err
    d = json.loads(out.out)
    assert d["robot"] == "ur10" and len(d["offset_deg"]) == 6 and d["targets"][0]["target"] == 1
    assert (tmp_path / "fig14_simulation.png").read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--targets", "0", "--offset-deg", "0.1,0.2"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "--offset-deg needs 7 values" in err
