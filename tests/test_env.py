"""The weather of a campaign: every visit records the air as the tracker reports it (/env), and `session
info` shows its range. Through the emScon TPI emulator (its weather as set by the tpi:// URL), the serial
tracker on a pty (its status temperature), and the engine on a tracker whose weather changes."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from helpers import run

from collector.campaign.engine import Engine
from collector.campaign.mcap_io import SegmentWriter
from collector.campaign.session import Session, info
from collector.services.demo import choose_targets, plan_for_targets, sim_cell_process
from drivers.base import Measurement, Weather
from drivers.fake import FakeRobot, FakeTracker
from drivers.sim.cell import Cell, CellConfig

pytestmark = [pytest.mark.sim, pytest.mark.timeout(120)]


def _plan_file(tmp_path: Path, capsys: pytest.CaptureFixture, *extra: str) -> Path:
    session = tmp_path / "s"
    code, _, err = run(["plan", "--sample-targets", "1", "--seed", "4", "--samples", "2", "--settle-s", "0",
                        "-o", str(session), *extra], capsys)
    assert code == 0, err
    return session


def _env(session: Path) -> list[dict]:
    return Session.open(session).read().env


@pytest.mark.parametrize("kind", ["tpi", "serial"])
def test_each_visit_records_the_trackers_weather(kind: str, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture) -> None:
    session = _plan_file(tmp_path, capsys)
    cell_file = tmp_path / "cell.toml"
    cell_file.write_text("")
    with sim_cell_process(cell_file, tracker=kind) as (robot, tracker, _sim):
        if kind == "tpi":  # the tracker is told the air (SetEnvironmentParams) and reports it back
            tracker += "?temperature_c=21.5&pressure_mbar=987.5&humidity_pct=41"
        code, out, err = run(["run", str(session), "--robot", robot, "--tracker", tracker], capsys)
    assert code == 0, err[-600:]
    env = _env(session)
    n_poses = 17
    assert len(env) == n_poses and sorted(e["pose"] for e in env) == list(range(n_poses))
    if kind == "tpi":
        assert {(e["temperature_c"], e["pressure_mbar"], e["humidity_pct"], e["source"]) for e in env} == {
            (21.5, 987.5, 41.0, "measurement")}
    else:  # the serial protocol's status line carries the temperature only (the emulator's: 20 °C)
        assert {(e["temperature_c"], e["pressure_mbar"], e["humidity_pct"], e["source"]) for e in env} == {
            (20.0, None, None, "status")}
    code, out, _ = run(["session", "info", str(session)], capsys)
    assert code == 0
    want = "air 21.50..21.50 °C, pressure 987.5..987.5 mbar, humidity 41..41 %RH" if kind == "tpi" \
        else "air 20.00..20.00 °C"
    assert f"weather over {n_poses} visits: {want}" in out


class WarmingTracker(FakeTracker):
    """The fake tracker with a weather station: 0.1 °C warmer, 0.5 mbar lower, 1 %RH more per measurement."""

    count = 0

    def measure(self, holder: int, n_samples: int = 50) -> Measurement:
        m = super().measure(holder, n_samples)
        k = WarmingTracker.count
        WarmingTracker.count += 1
        return replace(m, weather=Weather(20.0 + 0.1 * k, 1000.0 - 0.5 * k, 40.0 + k))


def test_session_info_gives_the_weathers_range_over_the_campaign(tmp_path: Path) -> None:
    cell = Cell(CellConfig.default())
    model = cell.model
    plan = plan_for_targets(model, choose_targets(cell, 1, np.random.default_rng(2)), n_fiducials=3,
                            samples=2)
    s = Session.create(tmp_path / "s", plan)
    WarmingTracker.count = 0
    with FakeRobot(cell) as robot, WarmingTracker(cell) as tracker:
        w = SegmentWriter(s.next_segment_path(), {"file": "segment-0001.mcap"}, plan=plan)
        try:
            assert Engine(plan, robot, tracker, (w,), model=model).run().complete
        finally:
            w.close()
    n = WarmingTracker.count  # 4 poses x 3 holders: the visit records its first holder's weather
    assert n == 12
    d = info(tmp_path / "s")
    assert d["env"]["temperature_c"]["min"] == pytest.approx(20.0)
    assert d["env"]["temperature_c"]["max"] == pytest.approx(20.0 + 0.1 * 9)  # the last visit's first
    assert d["env"]["pressure_mbar"] == {"min": pytest.approx(1000.0 - 0.5 * 9), "max": 1000.0, "n": 4}
    assert d["env"]["humidity_pct"]["max"] == pytest.approx(49.0)
    assert json.dumps(d["env"])  # JSON-able as `session info --json` prints it
