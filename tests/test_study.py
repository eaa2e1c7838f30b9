"""`localcal study domain`: error against joint distance from the target, on the simulated cell (whose
truth is known) and on the shipped real dense data (series B)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import run

from collector.cli import main
from collector.data import IPA_UR10
from collector.services import studies

SERIES_B = IPA_UR10 / "series_B_joint_configurations.csv"


SMALL = {"n_targets": 4, "n_tests": 4}  # a small cell per seed: each study here runs in well under 1 s


@pytest.fixture(scope="module")
def study():
    return studies.domain_study(spreads_deg=[2, 8], fiducials=[8], seed=1, seeds=3, **SMALL)


def test_local_beats_global_near_the_target_and_degrades_with_distance(study) -> None:
    rows = study["rows"]
    assert [(r["spread_deg"], r["fiducials"]) for r in rows] == [(2.0, 8), (8.0, 8)]
    assert study["seeds"] == [1, 2, 3]
    for r in rows:
        local, glob = r["local_p_median_mm"], r["global_p_median_mm"]
        assert r["distance_deg"][0] == 0.0
        assert local[0] < glob[0] / 5  # at the target the local calibration wins by far
        assert local[-1] > 2 * local[0]  # and loses its advantage far from it
        assert r["local_eta_median_deg"][0] < r["global_eta_median_deg"][0]
        # another target's local calibration is no substitute for the own one near the target
        assert r["other_local_p_median_mm"][0] > 3 * local[0]
        # three seeds: an interval of some width, near the pooled median, at every distance
        lo, hi, m = (np.array(r[k]) for k in ("local_p_lo_mm", "local_p_hi_mm", "local_p_median_mm"))
        assert np.all(lo < hi) and np.all(lo < 1.5 * m) and np.all(hi > m / 1.5)
    # a wider pattern generalises further: at the largest distance the ±8° domain does better
    assert rows[1]["local_p_median_mm"][-1] < rows[0]["local_p_median_mm"][-1]


def test_domain_of_interpolates_the_crossing() -> None:
    d = [0.0, 2.0, 4.0]
    assert studies.domain_of(d, [0.2, 0.3, 0.4], 0.1) == 0.0  # not even at the target
    assert studies.domain_of(d, [0.05, 0.06, 0.07], 0.1) == 4.0  # everywhere: the last distance
    # log p linear in d between 2° (0.08 mm) and 4° (0.2 mm): 0.1 mm at 2 + 2 ln(1.25) / ln(2.5)
    assert studies.domain_of(d, [0.05, 0.08, 0.2], 0.1) == pytest.approx(2 + 2 * np.log(1.25) / np.log(2.5))
    assert studies.domain_of(d, [0.05, None, 0.01], 0.1) == 0.0


def test_answer_is_consistent_with_the_curves() -> None:
    thr = 0.3
    res = studies.domain_study(spreads_deg=[2, 8], fiducials=[8], seed=1, seeds=3, threshold_mm=thr, **SMALL)
    for r in res["rows"]:
        p = np.array(r["local_p_median_mm"])
        d = np.array(r["distance_deg"])
        assert np.all(p[d <= r["domain_deg"]] <= thr)  # the domain keeps the threshold
        nxt = d[d > r["domain_deg"]]
        assert nxt.size == 0 or p[d == nxt[0]][0] > thr  # and ends where the curve crosses it
        assert r["domain_lo_deg"] <= r["domain_deg"] <= r["domain_hi_deg"]
    a = res["answer"]
    # the rule: the largest lower bound of the domain's interval, the pattern's median domain reported
    assert a["domain_lo_deg"] == max(r["domain_lo_deg"] for r in res["rows"])
    chosen = [r for r in res["rows"] if (r["fiducials"], r["spread_deg"]) == (a["fiducials"],
                                                                               a["spread_deg"])]
    assert a["domain_deg"] == chosen[0]["domain_deg"] > 0
    assert f"{a['domain_deg']:.1f}°" in a["text"] and "largest lower 90 % bound" in res["rule"]


def test_equal_configurations_give_equal_answers() -> None:
    """A pattern's row does not depend on which other patterns are studied, in which order or with
    repeats (issue 18: `--spreads-deg 2 --fiducials 16` said 0° where the default list said 2°)."""
    alone = studies.domain_study(spreads_deg=[2], fiducials=[16], seeds=2, **SMALL)
    among = studies.domain_study(spreads_deg=[8, 2, 1, 2], fiducials=[16, 8, 16], seeds=2, **SMALL)
    assert [(r["fiducials"], r["spread_deg"]) for r in among["rows"]] == [
        (8, 1.0), (8, 2.0), (8, 8.0), (16, 1.0), (16, 2.0), (16, 8.0)]
    assert alone["rows"] == [r for r in among["rows"] if (r["fiducials"], r["spread_deg"]) == (16, 2.0)]


def test_seeds_pool_the_single_seed_runs() -> None:
    """--seeds 3 is seeds 0, 1 and 2 run one by one, pooled: each seed's curve and domain are the single
    run's, and the pooled curve lies between the single curves, so its domain between their domains'
    envelope."""
    kw = {"spreads_deg": [2], "fiducials": [16], **SMALL}
    pooled = studies.domain_study(seed=0, seeds=3, **kw)["rows"][0]
    singles = [studies.domain_study(seed=s, seeds=1, **kw)["rows"][0] for s in (0, 1, 2)]
    assert pooled["per_seed"] == [s["per_seed"][0] for s in singles]
    for s in singles:  # one seed: the pooled curve is that seed's curve, its interval the point
        assert s["local_p_median_mm"] == s["per_seed"][0]["local_p_median_mm"]
        assert s["domain_lo_deg"] == s["domain_deg"] == s["domain_hi_deg"]
    curves = np.array([s["local_p_median_mm"] for s in singles])
    assert np.all(curves.min(0) <= pooled["local_p_median_mm"])
    assert np.all(pooled["local_p_median_mm"] <= curves.max(0))
    d, thr = pooled["distance_deg"], 0.1
    assert studies.domain_of(d, curves.max(0), thr) <= pooled["domain_deg"] <= studies.domain_of(
        d, curves.min(0), thr)


def test_exact_cell_keeps_every_domain() -> None:
    """Without hidden errors, compliance and noise the robot model is exact: every calibration is exact
    at every distance, so the largest domain is the largest distance tried."""
    res = studies.domain_study(spreads_deg=[4], fiducials=[8], n_targets=3, n_tests=2, error_scale=0.0,
                               compliance_rad_per_nm=0.0, noise_mm=0.0, threshold_mm=1e-6, seed=2, seeds=2)
    r = res["rows"][0]
    assert max(r["local_p_median_mm"]) < 1e-6 and max(r["global_p_median_mm"]) < 1e-6
    assert res["answer"]["domain_deg"] == max(studies.DISTANCES_DEG) and r["domain_is_lower_bound"]


def test_smaller_hidden_errors_give_a_larger_domain() -> None:
    """Against the cell's truth: the same cells with their hidden errors and compliance scaled down keep
    the threshold further from the target (the local calibration absorbs less error to begin with)."""
    kw = {"spreads_deg": [2], "fiducials": [16], "seeds": 3, **SMALL}
    full = studies.domain_study(**kw)["rows"][0]
    small = studies.domain_study(error_scale=0.3, compliance_rad_per_nm=1.5e-6, **kw)["rows"][0]
    assert small["global_p_median_mm"][0] < full["global_p_median_mm"][0] / 2
    assert small["domain_deg"] > full["domain_deg"] + 2.0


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
              "--seeds", "2", "--real", str(SERIES_B), "--json", "-o", str(tmp_path)])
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


def test_cli_two_spellings_of_the_default_print_the_same(capsys: pytest.CaptureFixture) -> None:
    small = ["study", "domain", "--seeds", "2", "--targets", "3", "--tests", "2"]
    implicit = run(small, capsys)
    explicit = run([*small, "--spreads-deg", "15,8,4,2,1,2", "--fiducials", "16,8,8"], capsys)
    assert implicit[0] == 0 and implicit == explicit
    out = implicit[1]
    assert out.startswith("what this measures: The paper (Sect. 6)") and "seeds 0-1" in out
    assert "\nrule: the pattern whose domain has the largest lower 90 % bound" in out
    assert "\nanswer: median p <= 0.1 mm" in out
