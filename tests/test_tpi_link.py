"""The tpi:// client against `localcal sim tpi` in its own process: 3D and 6DoF measurements against the
cell's truth, and each injected fault mapped to the driver error the campaign expects."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from helpers import run, stop_process

from calib import se3
from drivers.base import ConnectionLost, DriverError, MeasurementFailed, TrackerState
from drivers.registry import open_tracker
from drivers.sim.cell import Cell, CellConfig
from drivers.tpi.client import TpiGarbage, TpiTimeout, TpiTracker

pytestmark = [pytest.mark.sim, pytest.mark.timeout(60)]
REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}
_NET = f"127.{20 + os.getpid() % 200}.7"  # own addresses: no clash with other test files' simulators
PORT = 7700  # not 700: no privilege needed
_hosts = iter(range(10, 250))


@contextmanager
def sim_tpi(tmp_path: Path, *args: str, cell_file: Path | None = None, state: Path | None = None
            ) -> Iterator[tuple[str, Cell]]:
    """`localcal sim tpi` on a fresh loopback address, and a Cell on its shared state (the same arm)."""
    host = f"{_NET}.{next(_hosts)}"
    state = state or tmp_path / f"{host}.state"
    cell = Cell(CellConfig.load(cell_file), shared_state=state)
    argv = ["sim", "tpi", "--host", host, "--port", str(PORT), "--state", str(state), *args]
    if cell_file is not None:
        argv += ["--cell", str(cell_file)]
    proc = subprocess.Popen([sys.executable, "-m", "collector", *argv], cwd=REPO, env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("tpi_emulator: ready on tpi://"), proc.stderr.read() if proc.poll() else line
        yield f"tpi://{host}:{PORT}", cell
    finally:
        cell.close()
        stop_process(proc)


def truth_pose(cell: Cell) -> np.ndarray:
    t = cell.truth()
    return se3.inv(t.Y) @ t.flange_true @ t.X


def moved(cell: Cell) -> None:
    cell.set_joints(cell.actual_joints() + np.radians([0.5, -0.3, 0.2, 0.0, 0.4, 0.0]))


def test_3d_points_6dof_poses_weather_and_one_client_at_a_time(tmp_path: Path) -> None:
    with sim_tpi(tmp_path, "--init-s", "0.3") as (url, cell):
        moved(cell)
        with open_tracker(url + "?temperature_c=22.5&timeout_s=2") as tracker:
            assert isinstance(tracker, TpiTracker)
            assert tracker.identity.startswith("Leica emScon 3.6.0, tracker serial 1, reflector 1 RRR")
            st = tracker.status()
            assert st.state is TrackerState.OK and st.weather.temperature_c == 22.5
            assert st.weather.pressure_mbar == 1013.25  # the tracker's own value for the ones not given
            got = [tracker.measure(h, 20) for h in (1, 2, 3)]
            t0 = time.monotonic()  # the tracker takes one client: a second one is told so
            with pytest.raises(DriverError, match="another program is connected to the tracker"):
                open_tracker(url).connect()
            assert time.monotonic() - t0 < 5
            assert tracker.measure(1, 4).state is TrackerState.OK  # the first one is not disturbed
        truth = cell.truth().smr_true_mm
        for h, m in zip((1, 2, 3), got, strict=True):
            assert m.holder == h and m.n_samples == 20 and m.samples_mm.shape == (1, 3)
            assert np.linalg.norm(m.point_mm - truth[h - 1]) < 0.06  # 10 um point noise, 20 um / sqrt(20)
            assert 0.005 < m.std_mm.min() and m.std_mm.max() < 0.05  # the per-sample spread: 20 um
            assert m.weather.temperature_c == 22.5 and m.weather.humidity_pct == 50.0

        with open_tracker(url + "?mode=6dof") as tracker:  # the probe's pose is the end effector's
            moved(cell)
            p = tracker.measure_pose(40)
            want = truth_pose(cell)
            with pytest.raises(DriverError, match="use measure_pose"):
                tracker.measure(1, 4)
    assert np.linalg.norm(p.pose_mm[:3, 3] - want[:3, 3]) < 0.06
    dR = want[:3, :3].T @ p.pose_mm[:3, :3]
    assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 0.02
    assert np.allclose(p.pose_mm[3], [0, 0, 0, 1])
    assert p.std_mm.shape == (3,) and p.std_deg.shape == (3,) and p.weather.pressure_mbar == 1013.25


def test_each_fault_is_the_driver_error_the_campaign_expects(tmp_path: Path) -> None:
    """Measurements 0..6 of one emulator: ok, beam, ok (the retry), error, drop, stall, garbage."""
    faults = "beam@1,error@3,drop@4,stall@5,garbage@6"
    with sim_tpi(tmp_path, "--faults", faults) as (url, cell):
        with open_tracker(url) as tracker:
            tracker.measure(1, 10)
            with pytest.raises(MeasurementFailed) as err:  # beam broken: the campaign retries
                tracker.measure(2, 10)
            assert str(err.value) == ("tracker: holder 2: StartMeasurement: ES_RS_MeasurementStatusNotReady "
                                      "(10004)")
            assert err.value.state is TrackerState.BEAM_BROKEN
            m = tracker.measure(2, 10)  # the retry: the beam is found again first
            assert m.faults and m.faults[0].startswith("beam re-found by FindReflector at 1")
            assert np.linalg.norm(m.point_mm - cell.truth().smr_true_mm[1]) < 0.06
            with pytest.raises(DriverError) as err:  # an instrument fault: not a retry
                tracker.measure(3, 10)
            assert not isinstance(err.value, MeasurementFailed)
            assert "ES_RS_CommunicationWithSensorFailed (10015)" in str(err.value)
            with pytest.raises(ConnectionLost, match="closed the connection during StartMeasurement"):
                tracker.measure(3, 10)  # dropped socket
        with open_tracker(url + "?timeout_s=0.5") as tracker:  # resume: the emulator serves the next client
            t0 = time.monotonic()
            with pytest.raises(TpiTimeout, match="did not answer StartMeasurement in time"):
                tracker.measure(1, 20)  # stalled: bound = timeout_s + the 0.1 s stationary time
            assert 0.55 <= time.monotonic() - t0 < 2.0
        with open_tracker(url) as tracker, pytest.raises(TpiGarbage) as err:
            tracker.measure(1, 10)
        msg = str(err.value)
        assert "sent bytes that are not emScon TPI during StartMeasurement" in msg and "packet size -1" in msg
        assert "\n" not in msg
        with open_tracker(url) as tracker:
            m = tracker.measure(1, 10)
        assert np.linalg.norm(m.point_mm - cell.truth().smr_true_mm[0]) < 0.06


def test_packets_split_across_tcp_segments_give_the_same_result(tmp_path: Path) -> None:
    with sim_tpi(tmp_path, "--faults", "split") as (url, cell):
        moved(cell)
        with open_tracker(url + "?humidity_pct=40") as tracker:
            m = tracker.measure(1, 10)
        with open_tracker(url + "?mode=6dof") as tracker:
            p = tracker.measure_pose(10)
        assert np.linalg.norm(m.point_mm - cell.truth().smr_true_mm[0]) < 0.06
        assert m.weather.humidity_pct == 40
        assert np.linalg.norm(p.pose_mm[:3, 3] - truth_pose(cell)[:3, 3]) < 0.06


def test_initialize_is_bounded(tmp_path: Path) -> None:
    with sim_tpi(tmp_path, "--init-s", "1.5") as (url, _):
        t0 = time.monotonic()
        with pytest.raises(DriverError, match="did not answer Initialize in time"):
            open_tracker(url + "?init_timeout_s=1").connect()
        assert time.monotonic() - t0 < 1.9


def test_no_server_and_bad_sim_options_are_one_line_errors(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(DriverError, match=r"tracker at 127\.0\.0\.1:9: .*is the emScon server running"):
        open_tracker("tpi://127.0.0.1:9?timeout_s=1").connect()
    for args, message in [(["--host", "10.0.0.7"], "the TPI emulator binds to 127.0.0.0/8 only"),
                          (["--host", "127.0.0.1", "--faults", "smoke@1"], "unknown fault 'smoke'"),
                          (["--host", "127.0.0.1", "--faults", "beam"], "say which measurement, e.g. beam@3"),
                          ]:
        code, _, err = run(["sim", "tpi", *args], capsys)
        assert code != 0 and message in err and "Traceback" not in err and err.count("\n") == 1, err


@pytest.mark.timeout(120)
def test_a_campaign_through_tpi_records_what_the_fake_tracker_does_despite_a_beam_break_and_a_drop(
        tmp_path: Path) -> None:
    """`localcal run --robot ur://… --tracker tpi://…` against `sim ur` + `sim tpi` on one shared arm: a beam
    break is retried, a dropped socket stops the run cleanly, --resume finishes it, and every SMR centre is
    the one the in-process fake tracker records for the same plan (the cell is keyed by pose)."""
    pytest.importorskip("rtde_control")
    from calib.plan import save_plan
    from collector.campaign import session
    from collector.campaign.runner import run_session
    from collector.services.demo import choose_targets, plan_for_targets

    cell_file = tmp_path / "cell.toml"
    cell_file.write_text("[motion]\ntime_scale = 0.01\n")
    config = CellConfig.load(cell_file)
    targets = choose_targets(Cell(config), 1, np.random.default_rng(11))
    plan = plan_for_targets(Cell(config).model, targets, n_fiducials=8, samples=4, settle_s=0.01)
    plan_file = save_plan(plan, tmp_path / "plan.json")
    ref = tmp_path / "ref"
    assert run_session(ref, "fake", "fake", plan=plan_file, cell=Cell(config.replace(time_scale=0.0))
                       ).result.finished
    ur_host = f"{_NET}.{next(_hosts)}"
    state = tmp_path / "arm.state"
    ur = subprocess.Popen([sys.executable, "-m", "collector", "sim", "ur", "--host", ur_host, "--cell",
                           str(cell_file), "--state", str(state)], cwd=REPO, env=ENV, stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True)
    try:
        faults = ("--faults", "beam@5,drop@14")
        with sim_tpi(tmp_path, *faults, cell_file=cell_file, state=state) as (tpi_url, _):  # both starting
            ready = ur.stdout.readline()
            assert ready.startswith("ur_controller: ready"), ur.stderr.read() if ur.poll() else ready
            d = tmp_path / "s"
            args = [str(d), "--robot", f"ur://{ur_host}", "--tracker", tpi_url]
            r = subprocess.run([sys.executable, "-m", "collector", "run", *args, "--plan", str(plan_file)],
                               cwd=REPO, env=ENV, capture_output=True, text=True, timeout=60)
            assert r.returncode == 1 and "closed the connection" in r.stderr and "--resume" in r.stderr, \
                r.stderr[-800:]
            r = subprocess.run([sys.executable, "-m", "collector", "run", *args, "--resume"], cwd=REPO,
                               env=ENV, capture_output=True, text=True, timeout=60)
            assert r.returncode == 0 and f"campaign complete: {plan.n_poses} of {plan.n_poses}" in r.stdout, \
                r.stderr[-800:]
    finally:
        stop_process(ur)
    got, want = session.read_poses(d), session.read_poses(ref)
    np.testing.assert_array_equal(got.smr_mm, want.smr_mm)  # the same draws, carried as exact doubles
    info = session.info(d)
    assert [s["stop_reason"] for s in info["segments"]][-1] == "finished" and info["status"] == "complete"


def test_beam_states_from_the_cell_map_to_status_and_failures(tmp_path: Path) -> None:
    """In-process server (threads) on a Cell whose beam this test blocks: status, the re-lock, settling."""
    from drivers.sim.tpi_emulator import TpiEmulator, TpiServer

    cell = Cell(CellConfig.default().replace(time_scale=1.0, settle_s=1.0))  # 1.1 s not locked after a move
    with TpiServer(TpiEmulator(cell, initialized=True), "127.0.0.1", 0) as server, \
            open_tracker(server.url + "?timeout_s=2") as tracker:
        tracker.go_birdbath()
        first = tracker.measure(1, 10)
        cell.set_beam_blocked(True)
        assert tracker.status().state is TrackerState.BEAM_BROKEN
        with pytest.raises(MeasurementFailed, match="ES_RS_MeasurementStatusNotReady"):
            tracker.measure(2, 10)
        with pytest.raises(MeasurementFailed, match="FindReflector.*bring the SMR back into the beam"):
            tracker.measure(2, 10)  # still blocked: the re-lock fails and says what to do
        cell.set_beam_blocked(False)
        assert tracker.measure(2, 10).faults[0].startswith("beam re-found by FindReflector")
        cell.command_joints(cell.actual_joints() + np.radians(0.2), 1.0, 1.0)  # moving, then settling
        with pytest.raises(MeasurementFailed, match="ES_RS_NoStationaryResult") as err:
            tracker.measure(1, 10)
        assert err.value.state is TrackerState.NOT_LOCKED
        assert cell.wait_until_settled(10)
        assert tracker.status().state is TrackerState.OK
        assert np.linalg.norm(tracker.measure(1, 10).point_mm - first.point_mm) > 0.5  # the new pose
