"""The weather and the drift shown to the engineer: `report` (console and HTML), `eval` (tables and --json)
of a session whose simulated tracker drifts at a known rate and whose weather station steps at known
visits, of a table built from it with --drift-correct, and of an older recording without either."""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from helpers import run

from calib.plan import load_plan
from collector.campaign.engine import Engine
from collector.campaign.mcap_io import SegmentWriter, read_segment
from collector.campaign.session import Session
from collector.cli import main
from collector.reporting import environment
from drivers.base import Measurement, Weather
from drivers.fake import FakeRobot, FakeTracker
from drivers.sim.cell import Cell, CellConfig

pytestmark = [pytest.mark.sim, pytest.mark.timeout(180)]
RATE_MM_PER_H = np.array([36.0, -24.0, 18.0])  # the simulated tracker's drift, per simulated hour
TIME_SCALE = 0.01  # wall seconds per simulated second: the recorded (wall) rate is RATE / TIME_SCALE
# the weather station's air, from the k-th measurement on: inside the refraction rule (20.9 °C, +2.9 hPa
# from the first air), then outside it by pressure alone (-3.5 hPa)
START, INSIDE, OUTSIDE = Weather(20.0, 1000.0, 40.0), Weather(20.9, 1002.9, 60.0), Weather(20.0, 996.5, 40.0)
STEPS = ((0, START), (20, INSIDE), (40, OUTSIDE))


class SteppingWeather(FakeTracker):
    """The fake tracker with a weather station whose air steps at known measurements (STEPS)."""

    n = 0

    def measure(self, holder: int, n_samples: int = 50) -> Measurement:
        m = super().measure(holder, n_samples)
        w = [w for start, w in STEPS if self.n >= start][-1]
        self.n += 1
        return replace(m, weather=w)


def _cli(argv: list[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert not exc.value.code


@pytest.fixture(scope="module")
def drifting(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished campaign of 2 targets (34 poses) with a drift check after each target (3 reference
    visits), on a tracker drifting at RATE_MM_PER_H simulated, whose air steps as STEPS."""
    folder = tmp_path_factory.mktemp("weather") / "s"
    _cli(["plan", "--sample-targets", "2", "--seed", "3", "--samples", "2", "--settle-s", "0",
          "--drift-check", "every:1-targets", "-o", str(folder)])
    plan = load_plan(folder / "plan.json")
    # no repeatability draw: a reference visit sees the tracker's drift alone (and its point noise)
    cell = Cell(CellConfig.default().replace(drift_mm_per_h=RATE_MM_PER_H.tolist(), time_scale=TIME_SCALE,
                                             settle_s=0.0, repeatability_mm=0.0))
    s = Session.open(folder)
    with FakeRobot(cell) as robot, SteppingWeather(cell) as tracker:
        w = SegmentWriter(s.next_segment_path(), {"file": "segment-0001.mcap"}, plan=plan)
        try:
            assert Engine(plan, robot, tracker, (w,), model=cell.model).run().complete
        finally:
            w.close()
    return folder


def test_the_weather_flags_exactly_the_visits_beyond_the_refraction_rule(drifting: Path) -> None:
    w = environment.of_session(drifting, series=True)["weather"]
    s = w["series"]
    air = list(zip(s["temperature_c"], s["pressure_mbar"], s["humidity_pct"], strict=True))
    outside = [a == (OUTSIDE.temperature_c, OUTSIDE.pressure_mbar, OUTSIDE.humidity_pct) for a in air]
    assert sum(outside) > 0 and air.count((20.9, 1002.9, 60.0)) > 0  # both steps were visited
    assert s["flagged"] == outside  # 20.9 °C / +2.9 hPa is inside the rule, -3.5 hPa is not
    assert w["flagged_visits"] == sum(outside) and w["visits"] == 34 + 3  # every visit, every reference
    assert w["temperature_c"] == {"min": 20.0, "max": 20.9, "n": 37}
    assert w["pressure_mbar"]["min"] == 996.5 and w["pressure_mbar"]["max"] == 1002.9
    assert w["humidity_pct"]["max"] == 60.0 and w["sources"] == ["measurement"]
    assert w["first_flagged"]["pressure_mbar_change"] == pytest.approx(-3.5)
    assert s["t_s"] == sorted(s["t_s"]) and s["t_s"][0] >= 0


def test_eval_and_report_show_the_drift_rate_and_the_weather(drifting: Path, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture) -> None:
    code, out, err = run(["eval", str(drifting), "--json"], capsys)
    assert code == 0, err
    env = json.loads(out)["environment"]
    d = env["drift"]
    # the simulated rate in mm per recorded (wall) hour; each arrival at the reference pose draws its own
    # point error (~0.02 mm), against ~1 mm of drift over the campaign's second: ~4 % off here, and less
    # on a loaded machine (a longer campaign drifts further)
    truth = RATE_MM_PER_H / TIME_SCALE
    slope = np.asarray(d["drift_slope_xyz_mm_per_h"])
    assert np.linalg.norm(slope - truth) < 0.1 * np.linalg.norm(truth), (slope, truth)
    assert d["drift_slope_mm_per_h"] == pytest.approx(np.linalg.norm(slope))
    assert d["checks"] == d["planned"] == 3 and d["every"] == "1-targets"
    assert d["tolerance_mm"] == {"rms": 0.05, "max": 0.1}
    events = [e for e in Session.open(drifting).read().events if e["kind"] == "drift"]
    assert d["out_of_tolerance"] == len(events) >= 1 and d["actions"]["record"] == len(events)
    rms = [c["drift_rms_mm"] for c in d["reference_visits"]]
    assert rms[0] == 0.0 and rms[2] > rms[1] > 0.05 and d["max_drift_rms_mm"] == max(rms)
    assert [c["action"] for c in d["reference_visits"]][1:] == ["record", "record"]
    assert env["weather"]["temperature_c"]["max"] == 20.9 and env["weather"]["pressure_mbar"]["min"] == 996.5
    assert d["corrected_in_table"] is None  # no SESSION/table.json yet
    code, out, _ = run(["session", "info", str(drifting), "--json"], capsys)
    info = json.loads(out)
    assert info["drift"]["drift_rate_mm_per_h"] == pytest.approx(d["drift_slope_mm_per_h"])
    assert info["env"]["pressure_mbar"]["min"] == 996.5
    code, out, _ = run(["session", "info", str(drifting)], capsys)
    rate = re.search(r"rate ([0-9.]+) mm/h", out)
    assert rate and float(rate[1]) == pytest.approx(d["drift_slope_mm_per_h"], abs=2e-3)
    assert "pressure 996.5..1002.9 mbar" in out

    code, out, err = run(["eval", str(drifting)], capsys)
    assert code == 0, err
    assert "Weather over the campaign" in out and "changed enough to matter (±1 °C / ±3 hPa)" in out
    assert f"{env['weather']['flagged_visits']} of 37 visits" in out
    assert f"linear drift rate           │ {d['drift_slope_mm_per_h']:.3f} mm/h" in out
    assert f"out of tolerance            │ {len(events)} (record {len(events)})" in out

    # a table built with --drift-correct records it, and both eval TABLE and the report say so
    table = drifting / "table.json"
    code, out, err = run(["build", str(drifting), "-o", str(table), "--drift-correct"], capsys)
    assert code == 0, err
    try:
        code, out, err = run(["eval", str(table), "--json"], capsys)
        assert code == 0, err
        t = json.loads(out)["environment"]
        assert t["drift_correct"]["applied"] and t["drift_correct"]["reference_visits"] == 3
        assert t["drift"]["drift_slope_mm_per_h"] == pytest.approx(d["drift_slope_mm_per_h"])
        code, out, err = run(["report", str(drifting), "-o", str(tmp_path / "r"), "--drift-correct"], capsys)
        assert code == 0, err
        text = _text(out)
        assert "Weather over the campaign" in text and "Drift checks" in text and "wrote" in text
        assert f"linear drift rate {d['drift_slope_mm_per_h']:.3f} mm/h" in text
        page = (tmp_path / "r" / "report.html").read_text()
        for stem in ("fig_weather", "fig_drift"):
            assert f'<section id="{stem}">' in page and (tmp_path / "r" / f"{stem}.png").stat().st_size > 0
        assert "built with --drift-correct" in page  # SESSION/table.json, as its provenance records it
        assert "drift removed (--drift-correct)" in page  # this report's own data
        assert "1 °C or &gt;= 3 hPa" in page  # the rule, stated
    finally:
        table.unlink()


def test_a_table_whose_session_is_not_here_says_so(drifting: Path, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture) -> None:
    code, _, err = run(["build", str(drifting), "-o", str(tmp_path / "t.json")], capsys)
    assert code == 0, err
    moved = tmp_path / "t2.json"
    d = json.loads((tmp_path / "t.json").read_text())
    d["provenance"]["data"] = str(tmp_path / "gone")
    moved.write_text(json.dumps(d))
    code, out, err = run(["eval", str(moved), "--json"], capsys)
    assert code == 0, err
    env = json.loads(out)["environment"]
    assert env["drift_correct"] == {"applied": False} and "no session folder here" in env["note"]
    code, out, _ = run(["eval", str(moved)], capsys)
    text = _text(out)
    assert "built without --drift-correct" in text and "is no session folder here" in text


def _text(out: str) -> str:
    """Console tables as running text (cell borders and the wrapping of long cells taken out)."""
    return " ".join(re.sub(r"[│┃]", " ", out).split())


def _strip_env(folder: Path) -> None:
    """The session as a recording made before localcal recorded the air: its segments without /env."""
    for path in Session.open(folder).segment_paths():
        seg = read_segment(path)
        tmp = path.with_name("new.mcap")
        w = SegmentWriter(tmp, {"file": path.name})
        for r in seg.records:
            if r.topic != "/env":
                w(r)
        w.close()
        shutil.move(tmp, path)


def test_an_older_recording_without_weather_or_drift_says_so(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture) -> None:
    folder = tmp_path / "old"  # one target (17 poses), no drift checks
    assert run(["plan", "--sample-targets", "1", "--seed", "4", "--samples", "2", "--settle-s", "0", "-o",
                str(folder)], capsys)[0] == 0
    code, _, err = run(["run", str(folder), "--robot", "fake", "--tracker", "fake"], capsys)
    assert code == 0, err
    _strip_env(folder)
    assert Session.open(folder).read().env == []
    code, out, err = run(["eval", str(folder), "--json"], capsys)
    assert code == 0, err
    env = json.loads(out)["environment"]
    assert env["weather"]["recorded"] is False and "no /env records" in env["weather"]["note"]
    assert env["weather"]["temperature_c"] is None and env["weather"]["pressure_mbar"] is None
    assert env["drift"]["checks"] == 0 and "no reference visits" in env["drift"]["note"]
    code, out, err = run(["report", str(folder), "-o", str(tmp_path / "r")], capsys)
    assert code == 0, err
    text = _text(out)
    assert "weather no weather recorded" in text and "drift no drift checks" in text
    page = (tmp_path / "r" / "report.html").read_text()
    assert "fig_weather" not in page and "fig_drift" not in page
    assert "<li>Weather: no weather recorded" in page and "<li>Drift: no drift checks" in page
    code, out, err = run(["session", "info", str(folder)], capsys)
    assert code == 0 and "weather over" not in out, err
