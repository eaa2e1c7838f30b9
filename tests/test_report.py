"""`localcal report`: figures for a simulated campaign and for the shipped real data, the JSON equal to
`localcal eval`, the numbers against the simulation's truth, and the page rendered by headless Chromium."""

from __future__ import annotations

import html
import json
import re
from pathlib import Path

import numpy as np
import pytest
from helpers import run

from calib import triplet
from calib.kinematics import RobotModel
from calib.synthetic import make_campaign
from collector.data import IPA_UR10
from collector.reporting import browser, figures, report_html
from collector.services import offline, validate

DATA = Path(__file__).parent / "data"
CAMPAIGN = DATA / "campaign_small.csv"
SERIES_B = IPA_UR10 / "series_B_joint_configurations.csv"
SERIES_D = IPA_UR10 / "series_D_iso_cubes.csv"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def sim():
    return make_campaign(RobotModel.load("ur10"), n_targets=6, n_fiducials=16, seed=3)


@pytest.fixture(scope="module")
def sim_data(sim):
    return report_html.report_data(sim.poses, sim.model)


def test_cli_report_json_equals_eval(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    code, out, err = run(["report", str(CAMPAIGN), "--robot", "ur10", "-o", str(tmp_path), "--json"], capsys)
    assert code == 0, err
    d = json.loads(out)
    code, out, _ = run(["eval", str(CAMPAIGN), "--robot", "ur10", "--json"], capsys)
    assert code == 0
    assert d["evaluation"] == json.loads(out)  # the same numbers as `localcal eval`, every one
    ev = d["evaluation"]
    # the per-target arrays behind Figs. 10-11 give eval's medians
    assert np.median(d["targets"]["kappa_X_deg"]) == pytest.approx(ev["kappa_X_median_deg"])
    assert np.median(d["targets"]["dy_mm"]) == pytest.approx(ev["dy_median_mm"])
    assert np.std(d["beta"]["all_pairs_deg"], ddof=1) == pytest.approx(ev["beta_all_pairs_std_deg"])
    assert len(d["beta"]["all_pairs_deg"]) == ev["n_pairs_all"]
    assert d["robot"] == "ur10" and d["solver"] == "shah" and d["software"]["version"] != ""
    assert "environment" not in d and "environment" not in d["evaluation"]  # a CSV has no weather, no drift
    assert any(s.startswith("Weather and drift: the data is a file") for s in d["not_applicable"])
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert pngs == sorted(f"{s[0]}.png" for s in report_html.sections(d))
    assert {"fig06_distances.png", "fig09_errors.png", "fig13_sigma.png", "fig12_beta_targets.png"} <= {*pngs}
    for p in tmp_path.glob("*.png"):
        assert p.read_bytes()[:8] == PNG_MAGIC
    page = (tmp_path / "report.html").read_text()
    assert page.count("data:image/png;base64,") == len(pngs)  # self-contained: every figure embedded
    assert "src=\"http" not in page and "<script" not in page
    assert "campaign_small.csv" in page and "ur10" in page and "shah" in page


def test_report_numbers_against_the_truth(sim, sim_data) -> None:
    d = sim_data
    # rigid body: the SMR distances are the plate's true holder distances, std at the tracker noise level
    h = sim.holders_flange_mm
    true = [np.linalg.norm(h[a] - h[b]) for a, b in triplet.PAIRS]
    assert np.allclose(d["rigid_body"]["distance_mean_mm"], true, atol=0.01)
    assert all(0.01 < s < 0.06 for s in d["rigid_body"]["distance_std_mm"])  # 25 µm per point
    # targets: positions are the true sensor-frame poses of the target joints
    q_t = sim.poses.q_rad[sim.poses.is_target_pose]
    S_true = sim.truth.sensor_pose(q_t)
    assert np.abs(np.asarray(d["targets"]["position_mm"]) - S_true[:, :3, 3]).max() < 0.2
    # the paper's Fig. 8: beta of target-fiducial pairs is much narrower than of all pairs
    b = d["beta"]
    assert b["target_pairs_std_deg"] < 0.5 * b["all_pairs_std_deg"]
    assert d["evaluation"] == offline.evaluate(sim.poses, sim.model)
    # Fig. 12 defaults to the target of median sigma and the one of largest sigma
    sig = {t["target"]: t["sigma_deg"] for t in d["evaluation"]["targets"]}
    assert max(sig, key=sig.get) in map(int, b["per_target"])


def test_figures_for_simulated_session(tmp_path: Path, sim_data) -> None:
    written = report_html.write_report(sim_data, tmp_path)
    names = {p.stem for p in written}
    assert names >= {"fig04_05_targets", "fig06_distances", "fig07_psi", "fig08_beta", "fig09_errors",
                     "fig10_11_deviations", "fig12_beta_targets", "fig13_sigma", "fig_delta_theta", "report"}
    assert sim_data["not_applicable"] == []
    assert ("fig_correctors" in names) == bool(sim_data["evaluation"].get("correctors"))


def test_report_dense_real_data(tmp_path: Path) -> None:
    poses = offline.load_data(SERIES_B, preset="ipa-ur10")
    model = RobotModel.load("ur10")
    d = report_html.report_data(poses, model, holdout=60, seed=1)
    assert d["evaluation"] == offline.evaluate(poses, model, holdout=60, seed=1)
    h = d["holdout"]
    assert np.median(h["p_global_mm"]) == pytest.approx(d["evaluation"]["p_global_median_mm"])
    assert len(d["beta"]["all_pairs_deg"]) == len(poses) * (len(poses) - 1) // 2
    assert any("Figs. 4-5" in s for s in d["not_applicable"])
    assert any("rigid body" in s for s in d["not_applicable"])  # 6-DOF data: no SMR triplets
    written = {p.stem for p in report_html.write_report(d, tmp_path)}
    assert written - {"fig_correctors"} == {"fig08_beta", "fig09_errors", "fig_delta_theta", "report"}
    assert "do not apply" in (tmp_path / "report.html").read_text()


def test_corrector_section_side_by_side() -> None:
    poses = offline.load_data(SERIES_B, preset="ipa-ur10")
    model = RobotModel.load("ur10")
    d = report_html.report_data(poses, model, holdout=40, seed=2, corrector="nearest-local")
    ev = d["evaluation"]
    assert ev == offline.evaluate(poses, model, holdout=40, seed=2, corrector="nearest-local")
    sec = {s[0]: s for s in report_html.sections(d)}
    held, _ = figures.corrector_holdout(ev)
    rows = [r[0] for r in sec["fig_correctors"][2]]
    assert set(held) >= {"global", "nearest-local"}
    assert all(any(r.startswith(f"{n}:") for r in rows) for n in held)  # every corrector side by side
    assert figures.correctors(d)[:8] == PNG_MAGIC
    # one definition, one count: the correctors' section counts at Fig. 9's test poses
    fig9 = dict((k, v) for k, v, _ in sec["fig09_errors"][2])
    worse = dict((k, v) for k, v, _ in sec["fig_correctors"][2])["nearest-local: worse than global / bound95 "
                                                                 "coverage"]
    assert int(worse.split(" / ")[0]) == fig9["local worse than global (η or p)"] == ev["n_local_worse"]
    # degenerate and unphysical local fits are counted and marked, not plotted as results
    h = d["holdout"]
    wild = figures.unphysical(h["p_local_mm"], h["p_global_mm"])
    marked = dict((k, v) for k, v, _ in sec["fig_delta_theta"][2])["degenerate or unphysical local fits"]
    assert marked == int((np.asarray(h["degenerate"]) | wild).sum()) >= ev["n_degenerate"] > 0
    assert "Crosses: degenerate local fits" in sec["fig_delta_theta"][3]


def test_report_coverage_is_at_held_out_poses_only(sim_data) -> None:
    """issue 18 item 4: a campaign's corrector figures and bound coverage are those at its target poses
    (fitted on the fiducials), never the cross-validation on whose poses the bound factors are fitted;
    the coverage per band of distance to the data is shown beside them."""
    ev = sim_data["evaluation"]
    assert ev["mode"] == "campaign" and ev.get("cross_validation", {}).get("correctors")
    held, where = figures.corrector_holdout(ev)
    assert held is ev["correctors"] and "target poses" in where
    box = dict(report_html.summary_box(ev, None))
    best = min((n for n in held if n not in ("global", "auto")), key=lambda n: held[n]["p_median_mm"])
    cover = box["predicted 95 % bound held at (p / η)"]
    assert cover.startswith(f"{100 * held[best]['bound95_coverage']:.1f} / "
                            f"{100 * held[best]['eta_bound95_coverage']:.1f} % of {held[best]['n']}")
    sec = {s[0]: s for s in report_html.sections(sim_data)}
    rows = dict((k, v) for k, v, _ in sec["fig_correctors"][2])
    for n in held:
        if n == "auto":
            continue
        bands = [b for b in held[n]["coverage_by_distance"] if b["n"]]
        cell = rows[f"{n}: 95 % bound held (p / η) by distance to the data"]
        assert cell.count(" of ") == len(bands) and sum(b["n"] for b in bands) == held[n]["n"], n


def test_report_bad_option_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    code, out, err = run(["report", str(CAMPAIGN), "--robot", "ur10", "-o", str(tmp_path),
                          "--beta-targets", "99"], capsys)
    assert code == 2 and err.startswith("localcal: error: ") and err.count("\n") == 1
    assert "99" in err


NO_CHROMIUM = "no Chromium on this machine: `make browser` installs Debian's chromium (as root)"
needs_chromium = pytest.mark.skipif(browser.find() is None, reason=NO_CHROMIUM)
# appended to a copy of a page (the pages themselves carry no script): after load, every image decoded with
# a size, and the document no wider than the 1280 px window, written into the DOM that --dump-dom prints
PROBE = """<script>window.addEventListener('load', () => {
  const imgs = [...document.images];
  const r = {images: imgs.length, broken: imgs.filter(i => !i.complete || i.naturalWidth === 0).length,
             scroll_width: document.documentElement.scrollWidth, window_width: window.innerWidth,
             wide: [...document.querySelectorAll('body *')].filter(e => e.getBoundingClientRect().right >
                   window.innerWidth + 0.5).map(e => e.tagName + (e.id ? '#' + e.id : '')).slice(0, 5)};
  const pre = document.createElement('pre'); pre.id = 'probe'; pre.textContent = JSON.stringify(r);
  document.body.appendChild(pre);
});</script>"""


def probe(page: Path, tmp_path: Path) -> dict:
    """Load the page (with PROBE) in headless Chromium at 1280 px; what PROBE found."""
    copy = tmp_path / f"probe-{page.name}"
    copy.write_text(page.read_text().replace("</body>", PROBE + "</body>"))
    r = browser.run(browser.find(), ["--window-size=1280,1600", "--virtual-time-budget=10000", "--dump-dom",
                                     copy.as_uri()], timeout_s=120)
    found = re.search(r'<pre id="probe">(.*?)</pre>', r.stdout, re.S)
    assert found, r.stdout[-500:]
    return json.loads(html.unescape(found.group(1)))


@needs_chromium
def test_page_renders_in_headless_chromium(tmp_path: Path, sim_data) -> None:
    """The screenshot shows the figures; every figure loaded and nothing wider than 1280 px, on the report
    page and the validation page; the probe itself sees a broken image and an overflow (it can fail)."""
    from PIL import Image

    report_html.write_report(sim_data, tmp_path)
    shot = tmp_path / "shot.png"
    browser.run(browser.find(), [f"--screenshot={shot}", "--window-size=1280,1600",
                                 (tmp_path / "report.html").as_uri()], timeout_s=120)
    img = np.asarray(Image.open(shot).convert("L"), dtype=float)
    assert img.shape == (1600, 1280)
    # figures drawn: the figure column holds dark plot pixels, the page is not blank
    assert (img[:, :850] < 100).mean() > 0.005
    n_fig = len(report_html.sections(sim_data))
    r = probe(tmp_path / "report.html", tmp_path)
    assert r["images"] == n_fig and r["broken"] == 0, r
    assert r["scroll_width"] <= r["window_width"] == 1280 and not r["wide"], r
    val = tmp_path / "validation"
    report_html.write_validation(validate.offline_report(validate.read_commanded(SERIES_D),
                                                         RobotModel.load("ur10")), val)
    r = probe(val / "validation.html", tmp_path)
    assert r["images"] == 1 and r["broken"] == 0 and r["scroll_width"] <= 1280 and not r["wide"], r
    bad = tmp_path / "bad.html"
    bad.write_text((tmp_path / "report.html").read_text().replace(
        "<main>", "<main><img src='data:image/png;base64,AAAA'><div style='width:2000px'>wide</div>"))
    r = probe(bad, tmp_path)
    assert r["broken"] == 1 and r["scroll_width"] > 1280 and "DIV" in r["wide"], r


@needs_chromium
def test_report_pdf_is_the_page_printed(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    code, out, err = run(["report", str(CAMPAIGN), "--robot", "ur10", "-o", str(tmp_path), "--pdf"], capsys)
    assert code == 0, err
    pdf = (tmp_path / "report.pdf").read_bytes()
    assert pdf[:5] == b"%PDF-" and len(pdf) > 100_000  # the figures are in it
    assert "report.pdf" in out and not list(tmp_path.glob(".*.tmp"))


def test_report_pdf_without_chromium_says_how_to_get_it(tmp_path: Path, capsys: pytest.CaptureFixture,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "bin").mkdir()
    monkeypatch.setenv("PATH", str(tmp_path / "bin"))
    code, out, err = run(["report", str(CAMPAIGN), "--robot", "ur10", "-o", str(tmp_path / "r"), "--pdf"],
                         capsys)
    assert code == 2 and err.count("\n") == 1 and "apt-get install chromium" in err, err
    assert not (tmp_path / "r").exists()  # said before any work


# ---- header, summary box, glossary, figure layout (issue 17) -------------------------------------------
@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A two-target campaign recorded by the engine on the in-process simulated cell."""
    from collector.campaign.runner import run_session
    from collector.services.demo import choose_targets, plan_for_targets
    from drivers.sim.cell import Cell, CellConfig

    cell = Cell(CellConfig.default())
    plan = plan_for_targets(cell.model, choose_targets(cell, 2, np.random.default_rng(5)), samples=4)
    d = tmp_path_factory.mktemp("rec") / "s"
    assert run_session(d, "fake", "fake", plan=plan, cell=cell).result.complete
    return d


def test_header_and_summary_of_a_session(recorded: Path, tmp_path: Path) -> None:
    from collector.campaign import session

    poses = session.read_poses(recorded)
    d = report_html.report_data(poses, RobotModel.load("ur10"), session=str(recorded), operator="A. Engineer")
    h = d["header"]
    seg = session.Session.open(recorded).meta["segments"][0]
    assert h["measured_utc"] == f"{seg['started_utc']} – {seg['stopped_utc']}"
    assert seg["tracker_identity"] in h["tracker"]
    # the runner recorded what the robot reports of its controller (the fake: its model, no version)
    assert seg["robot_controller_model"] == "ur10" and seg["robot_controller_version"] is None
    assert h["controller"] == "ur10, version not reported (fake)"
    assert h["operator"] == "A. Engineer" and h["solver"] == "shah" and h["robot_model"] == "ur10"
    assert h["localcal"] == report_html.software_version()
    box = dict(d["summary"])
    assert box["global calibration, median p / η"].startswith(f"{d['evaluation']['p_global_median_mm']:.3f}")
    report_html.write_report(d, tmp_path)
    page = (tmp_path / "report.html").read_text()
    assert "A. Engineer" in page and "Summary" in page and "best corrector" in page
    assert "ur10, version not reported (fake)" in page
    for symbol, _ in report_html.GLOSSARY:  # every symbol of the page explained on it
        assert f"<b>{symbol}</b>" in page


def test_a_file_says_what_it_does_not_record(sim_data: dict) -> None:
    page = report_html.page(sim_data, report_html.render(sim_data))
    assert "measured (UTC)</td><td>not recorded in the data" in page
    v = {"blocks": [{"label": "corrected (field)", "cycles": 30,
                     "summary": {"AP_P_median_mm": 0.021, "RP_l_max_mm": 0.004}}]}
    rows = dict(report_html.summary_box(sim_data["evaluation"], v))
    assert rows["ISO 9283 corrected (field): AP_P median / RP_l max"] == "0.021 mm / 0.004 mm (30 cycles)"


def test_fig6_has_no_axis_offset_and_figs10_11_are_markers(sim_data: dict) -> None:
    fig = figures.distances_figure(sim_data)
    fig.canvas.draw()
    for ax in fig.axes:
        assert ax.xaxis.get_offset_text().get_text() == "" and "µm" in ax.get_xlabel()
    fig = figures.deviations_figure(sim_data)
    lines = [ln for ax in fig.axes for ln in ax.get_lines()]
    assert len(lines) == 4 and all(ln.get_linestyle() == "None" and ln.get_marker() == "o" for ln in lines)
