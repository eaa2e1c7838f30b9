"""`localcal study domain`: error against joint distance from the target, on the simulated cell (whose
truth is known) and on the shipped real dense data (series B)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from collector.cli import main
from collector.data import IPA_UR10
from collector.services import studies

SERIES_B = IPA_UR10 / "series_B_joint_configurations.csv"


@pytest.fixture(scope="module")
def study():
    return studies.domain_study(spreads_deg=[2, 8], fiducials=[8], n_targets=4, n_tests=4, seed=1)


def test_local_beats_global_near_the_target_and_degrades_with_distance(study) -> None:
    rows = study["rows"]
    assert [(r["spread_deg"], r["fiducials"]) for r in rows] == [(2.0, 8), (8.0, 8)]
    for r in rows:
        local, glob = r["local_p_median_mm"], r["global_p_median_mm"]
        assert r["distance_deg"][0] == 0.0
        assert local[0] < glob[0] / 5  # at the target the local calibration wins by far
        assert local[-1] > 2 * local[0]  # and loses its advantage far from it
        assert r["local_eta_median_deg"][0] < r["global_eta_median_deg"][0]
        # another target's local calibration is no substitute for the own one near the target
        assert r["other_local_p_median_mm"][0] > 3 * local[0]
    # a wider pattern generalises further: at the largest distance the ±8° domain does better
    assert rows[1]["local_p_median_mm"][-1] < rows[0]["local_p_median_mm"][-1]


def test_answer_is_consistent_with_the_curves(study) -> None:
    thr = 0.3
    res = studies.domain_study(spreads_deg=[2, 8], fiducials=[8], n_targets=4, n_tests=4, seed=1,
                               threshold_mm=thr)
    for r in res["rows"]:
        p = np.array(r["local_p_median_mm"])
        d = np.array(r["distance_deg"])
        if r["max_distance_deg"] is None:
            assert p[0] > thr
        else:
            assert np.all(p[d <= r["max_distance_deg"]] <= thr)
            nxt = d[d > r["max_distance_deg"]]
            assert nxt.size == 0 or p[d == nxt[0]][0] > thr
    best = max(r["max_distance_deg"] or -1 for r in res["rows"])
    assert res["answer"]["max_distance_deg"] == best


def test_exact_cell_keeps_every_domain() -> None:
    """Without hidden errors, compliance and noise the robot model is exact: every calibration is exact
    at every distance, so the largest domain is the largest distance tried."""
    res = studies.domain_study(spreads_deg=[4], fiducials=[8], n_targets=3, n_tests=2, error_scale=0.0,
                               compliance_rad_per_nm=0.0, noise_mm=0.0, threshold_mm=1e-6, seed=2)
    r = res["rows"][0]
    assert max(r["local_p_median_mm"]) < 1e-6 and max(r["global_p_median_mm"]) < 1e-6
    assert res["answer"]["max_distance_deg"] == max(studies.DISTANCES_DEG)


def test_real_series_b_error_grows_with_neighbour_distance() -> None:
    rl = studies.real_curve(SERIES_B, N=16, n_tests=60, seed=0, windows=5)
    w = rl["windows"]
    dth = [x["delta_theta_median_deg"] for x in w]
    assert dth == sorted(dth)
    assert w[0]["p_median_mm"] < rl["global_p_median_mm"]
    assert w[-1]["p_median_mm"] > w[0]["p_median_mm"]


def test_cli_study_domain(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["study", "domain", "--spreads-deg", "2,6", "--fiducials", "8", "--targets", "3", "--tests", "2",
              "--real", str(SERIES_B), "--json", "-o", str(tmp_path)])
    out = capsys.readouterr()
    assert exc.value.code in (0, None), out.err
    d = json.loads(out.out)
    assert len(d["rows"]) == 2 and "real" in d
    assert {p.name for p in tmp_path.glob("*.png")} == {"domain_error_vs_distance.png",
                                                        "domain_real_series_b.png"}
    with pytest.raises(SystemExit) as exc:
        main(["study", "domain", "--fiducials", "40"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and err.startswith("localcal: error: --fiducials 40")
