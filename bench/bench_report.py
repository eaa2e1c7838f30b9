"""Report benchmark (not a test): `localcal report` of a paper-sized campaign, target <= 5 s.

Run from the repository root: `.venv/bin/python bench/bench_report.py`.

Paper-sized: KUKA LWR 4+, 50 targets x 17 poses (850), SMR data. Timed separately: the numbers
(report_data: the eval summary, one campaign solve, 360,000 beta pairs), the figures (matplotlib Agg),
and the page; then `localcal simulate` (8 targets) and `localcal study domain` with their defaults.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from calib.kinematics import RobotModel
from calib.synthetic import make_campaign
from collector.reporting import report_html
from collector.services import studies

TARGET_S = 5.0


def main() -> None:
    c = make_campaign(RobotModel.load("kuka-lwr4p"), n_targets=50, n_fiducials=16, seed=0)
    t0 = time.perf_counter()
    data = report_html.report_data(c.poses, c.model)
    t1 = time.perf_counter()
    pngs = report_html.render(data)
    t2 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        page = report_html.page(data, pngs)
        (Path(d) / "report.html").write_text(page)
    t3 = time.perf_counter()
    total = t3 - t0
    print(f"report of {len(c.poses)} poses ({data['evaluation']['n_targets']} targets): "
          f"numbers {t1 - t0:.2f} s, "
          f"{len(pngs)} figures {t2 - t1:.2f} s, page {t3 - t2:.2f} s ({len(page) / 1e6:.1f} MB); "
          f"total {total:.2f} s (target <= {TARGET_S:.0f} s: {'ok' if total <= TARGET_S else 'MISSED'})")
    if report_html.has_correctors():
        t0 = time.perf_counter()
        report_html.render(report_html.report_data(c.poses, c.model, corrector="all"))
        print(f"report with --corrector all (every corrector side by side): {time.perf_counter() - t0:.2f} s")
    t0 = time.perf_counter()
    sim = studies.simulate_section43()
    t1 = time.perf_counter()
    print(f"simulate (8 targets x 17 poses, all IK solutions): {t1 - t0:.2f} s; medians scenario 1 "
          f"{sim['s1_p_median_mm']:.3f} mm, scenario 2 {sim['s2_p_median_mm']:.4f} mm")
    t0 = time.perf_counter()
    res = studies.domain_study()
    t1 = time.perf_counter()
    print(f"study domain (5 spreads x 2 fiducial counts): {t1 - t0:.2f} s; {res['answer']['text']}")


if __name__ == "__main__":
    main()
