"""The unmodified ur-rtde client and drivers.ur.robot.URRobot against the fake UR controller.

Both sides run in their own processes (the ur-rtde constructors hold the GIL), each test on its own
loopback address, every process bounded by a timeout. The controller and the test share the Cell's state
file, so the test checks what the client reads against the simulated arm itself.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rtde_control")

from helpers import dashboard  # noqa: E402

from drivers.sim.cell import Cell, CellConfig  # noqa: E402

pytestmark = [pytest.mark.sim, pytest.mark.timeout(60)]
REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}
Q_TARGET = [0.1, -1.2, 1.1, -0.6, 1.4, 0.2]
# one loopback address per test (the UR ports are fixed); the second octet keeps two runs of this file apart
_NET = f"127.{10 + os.getpid() % 240}.0"


@contextmanager
def controller(host: str, tmp_path: Path, version: str = "5.11.0", time_scale: float = 0.0) -> Iterator[
        tuple[subprocess.Popen, Cell]]:
    """The fake controller in a subprocess and a Cell on the same shared state (the same arm)."""
    toml = tmp_path / "cell.toml"
    toml.write_text(f"[motion]\ntime_scale = {time_scale}\nsettle_s = 0.05\n")
    state = tmp_path / "cell.state"
    proc = subprocess.Popen(
        [sys.executable, "-m", "collector", "sim", "ur", "--host", host, "--cell", str(toml), "--state",
         str(state), "--version", version],
        cwd=REPO, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        line = proc.stdout.readline()  # the ready line (or EOF if it failed)
        ready = line.startswith("ur_controller: ready")
        assert ready, proc.stderr.read() if proc.poll() is not None else line
        cell = Cell(CellConfig.load(toml), shared_state=state)
        yield proc, cell
        cell.close()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()


def client(code: str, host: str, timeout_s: float = 30.0, stdin: bool = False) -> subprocess.Popen:
    """A client process; it prints JSON lines. `timeout` bounds it even if ur-rtde hangs in C++."""
    script = "import json, sys, time\nimport numpy as np\nHOST = sys.argv[1]\n" + textwrap.dedent(code)
    return subprocess.Popen(["timeout", "-s", "KILL", str(timeout_s), sys.executable, "-c", script, host],
                            cwd=REPO, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            stdin=subprocess.PIPE if stdin else subprocess.DEVNULL)


def results(proc: subprocess.Popen, timeout_s: float = 40.0) -> list[dict]:
    out, err = proc.communicate(timeout=timeout_s)
    lines = [json.loads(s) for s in out.splitlines() if s.startswith("{")]
    assert proc.returncode == 0, f"client exit {proc.returncode}: {out[-2000:]} {err[-2000:]}"
    return lines


def next_json(proc: subprocess.Popen) -> dict:
    """The client's next JSON line (ur-rtde prints its own chatter, e.g. 'Reconnecting...', on stdout)."""
    for line in proc.stdout:
        if line.startswith("{"):
            return json.loads(line)
    raise AssertionError(f"client ended early: {proc.stderr.read()[-2000:]}")


BACKEND_PRELUDE = """
from drivers.base import MotionLimits, ProtectiveStop, ConnectionLost, DriverError
from drivers.ur.robot import URRobot
LIMITS = MotionLimits(np.full(6, -2 * np.pi), np.full(6, 2 * np.pi), 3.0, 10.0)  # the UR10's joint range
robot = URRobot(HOST, LIMITS, reconnect_timeout_s=3.0)
robot.connect()
def emit(**kw):
    print(json.dumps(kw), flush=True)
"""


def backend_client(code: str, host: str, **kw: object) -> subprocess.Popen:
    """A client process that has connected a URRobot as `robot` before running `code`."""
    return client(BACKEND_PRELUDE + textwrap.dedent(code), host, **kw)


def test_unmodified_client_moves_the_cell_5x(tmp_path: Path) -> None:
    """ur-rtde as shipped: handshake, sync and async moveJ, read-back, stopScript; the Cell moved."""
    with controller(f"{_NET}.20", tmp_path) as (_, cell):
        proc = client(f"""
            import rtde_control, rtde_receive
            r = rtde_receive.RTDEReceiveInterface(HOST)
            c = rtde_control.RTDEControlInterface(HOST)
            ok = c.moveJ({Q_TARGET}, 1.0, 1.4)
            time.sleep(0.02)
            print(json.dumps(dict(ok=ok, q=r.getActualQ(), safety=r.getSafetyMode(), mode=r.getRobotMode(),
                                  pstop=r.isProtectiveStopped(), running=c.isProgramRunning())), flush=True)
            ok = c.moveJ([0.0] * 6, 1.0, 1.4, True)
            for _ in range(200):
                if c.getAsyncOperationProgress() < 0 and max(map(abs, r.getActualQ())) < 1e-9:
                    break
                time.sleep(0.005)
            print(json.dumps(dict(ok=ok, q=r.getActualQ())), flush=True)
            c.stopScript()
            print(json.dumps(dict(running=c.isProgramRunning())), flush=True)
            c.disconnect(); r.disconnect()
        """, f"{_NET}.20")
        sync, asyn, stopped = results(proc)
        moves, q_end = cell.move_count, cell.actual_joints()
    assert sync == {**sync, "ok": True, "safety": 1, "mode": 7, "pstop": False, "running": True}
    np.testing.assert_allclose(sync["q"], Q_TARGET, atol=1e-9)
    assert asyn["ok"] is True
    np.testing.assert_allclose(asyn["q"], 0.0, atol=1e-9)
    assert stopped == {"running": False}
    assert moves == 2  # both moveJ reached the simulated arm (to Q_TARGET, then back to zero)
    np.testing.assert_allclose(q_end, 0.0, atol=1e-12)


def test_backend_moves_on_10x(tmp_path: Path) -> None:
    """PolyScope X 10.7: RTDE only, control script already PLAYING; URRobot moves and reads back."""
    with controller(f"{_NET}.21", tmp_path, version="10.7.0") as (_, cell):
        proc = backend_client(f"""
            q = robot.move_joints(np.array({Q_TARGET}), 1.0, 2.0)
            s = robot.status()
            emit(q=q.tolist(), safety=str(s.safety), mode=s.mode, connected=s.connected)
            robot.close()
        """, f"{_NET}.21")
        (res,) = results(proc)
        np.testing.assert_allclose(res["q"], Q_TARGET, atol=1e-9)
        np.testing.assert_allclose(cell.actual_joints(), Q_TARGET, atol=1e-12)
    assert res == {**res, "safety": "normal", "mode": "running", "connected": True}


def test_protective_stop_mid_move_is_reported_and_blocks_further_moves(tmp_path: Path) -> None:
    """SIGUSR1 to the controller halfway through a real-time move: ProtectiveStop; the next is not sent."""
    with controller(f"{_NET}.22", tmp_path, time_scale=1.0) as (ctl, cell):
        proc = backend_client(f"""
            emit(step="moving")
            try:
                robot.move_joints(np.array({Q_TARGET}), 1.0, 2.0)
                emit(raised=None)
            except ProtectiveStop as exc:
                emit(raised=str(exc), status=str(robot.status().safety), q=robot.read_joints().tolist())
            try:
                robot.move_joints(np.zeros(6), 1.0, 2.0)
                emit(raised=None)
            except ProtectiveStop as exc:
                emit(raised=str(exc), q=robot.read_joints().tolist())
            robot.close()
        """, f"{_NET}.22")
        assert next_json(proc) == {"step": "moving"}
        moves_before = cell.move_count
        time.sleep(0.6)
        ctl.send_signal(signal.SIGUSR1)
        first, second = results(proc)
        assert cell.move_count == moves_before + 1  # the refused second move never reached the arm
        q_stop = cell.actual_joints()
    assert "protective stop during the move" in first["raised"] and first["status"] == "protective_stop"
    assert "protective stop before the move" in second["raised"]
    np.testing.assert_allclose(first["q"], q_stop, atol=1e-9)
    np.testing.assert_allclose(second["q"], q_stop, atol=1e-9)
    assert not np.allclose(q_stop, Q_TARGET, atol=1e-3)  # halted short of the target


def test_dropped_connection_receive_reconnects(tmp_path: Path) -> None:
    """SIGUSR2 drops every socket: the receive interface sees it (isConnected False) and reconnect() works."""
    with controller(f"{_NET}.23", tmp_path) as (ctl, cell):
        cell.set_joints(np.array(Q_TARGET))
        proc = client("""
            import rtde_receive
            r = rtde_receive.RTDEReceiveInterface(HOST)
            print(json.dumps(dict(step="dropme", connected=r.isConnected())), flush=True)
            for _ in range(400):
                if not r.isConnected():
                    break
                time.sleep(0.005)
            dropped = not r.isConnected()
            ok = r.reconnect()
            print(json.dumps(dict(dropped=dropped, reconnected=ok, q=r.getActualQ())), flush=True)
            r.disconnect()
        """, f"{_NET}.23")
        assert next_json(proc) == {"step": "dropme", "connected": True}
        ctl.send_signal(signal.SIGUSR2)
        (res,) = results(proc)
    assert res["dropped"] and res["reconnected"]
    np.testing.assert_allclose(res["q"], Q_TARGET, atol=1e-12)


def test_dead_controller_is_connection_lost_within_bound(tmp_path: Path) -> None:
    """The controller goes away: the backend gives up after reconnect_timeout_s with ConnectionLost."""
    with controller(f"{_NET}.26", tmp_path) as (ctl, _):
        proc = backend_client(f"""
            robot.move_joints(np.array({Q_TARGET}), 1.0, 2.0)
            emit(step="killme")
            sys.stdin.readline()
            t = time.monotonic()
            try:
                robot.move_joints(np.zeros(6), 1.0, 2.0)
                emit(raised=None)
            except ConnectionLost as exc:
                emit(raised=str(exc), after_s=time.monotonic() - t)
            robot.close()
        """, f"{_NET}.26", stdin=True)
        assert next_json(proc) == {"step": "killme"}
        ctl.send_signal(signal.SIGTERM)
        ctl.wait(timeout=5)
        proc.stdin.write("\n")
        proc.stdin.flush()
        (lost,) = results(proc)
    assert f"lost the connection to the UR controller at {_NET}.26" in lost["raised"]
    assert lost["after_s"] < 3.0 + 2.0  # reconnect_timeout_s = 3 s plus the interfaces' disconnects


def test_dashboard_lines(tmp_path: Path) -> None:
    """Dashboard server answers the lines the client relies on (welcome, version, serial, stop)."""
    with controller(f"{_NET}.24", tmp_path) as _:
        with socket.create_connection((f"{_NET}.24", 29999), timeout=5) as s:
            f = s.makefile("rw")
            assert f.readline().startswith("Connected: Universal Robots Dashboard Server")
            replies = {}
            for cmd in ("PolyscopeVersion", "get serial number", "is in remote control", "stop", "bogus"):
                f.write(cmd + "\n")
                f.flush()
                replies[cmd] = f.readline().strip()
    assert replies["PolyscopeVersion"].startswith("URSoftware 5.11.0.")
    assert replies["get serial number"].isdigit()
    assert replies["is in remote control"] == "true" and replies["stop"] == "Stopped"
    assert replies["bogus"].startswith("could not understand")


@pytest.mark.parametrize("args, message", [
    (["--host", "10.1.2.3"], "not a loopback address"),
    (["--host", "0.0.0.0"], "not a loopback address"),
    (["--host", f"{_NET}.25", "--version", "7.1"], "is not a UR software version"),
])
def test_controller_refuses_bad_arguments_in_one_line(args: list[str], message: str) -> None:
    proc = subprocess.run([sys.executable, "-m", "collector", "sim", "ur", *args], cwd=REPO, env=ENV,
                          capture_output=True, text=True, timeout=20)
    assert proc.returncode == 2
    assert message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


# ---- dropped connections (SIGUSR2 closes every socket; the controller and its control script stay up) ----
# ur-rtde 1.6.5's control interface segfaults in its own receive thread after such a drop (see
# drivers/ur/worker.py), so these tests check the client's exit code: -11 / 139 would fail them.

@pytest.mark.parametrize("wait_s", [0.0, 0.5], ids=["move-at-once", "move-later"])
def test_drop_while_idle_then_move_reconnects(tmp_path: Path, wait_s: float) -> None:
    """Drop while idle: the next move reconnects, runs, and the arm state read back is the Cell's."""
    host = f"{_NET}.{30 + int(wait_s > 0)}"
    with controller(host, tmp_path) as (ctl, cell):
        proc = backend_client(f"""
            robot.move_joints(np.array({Q_TARGET}), 1.0, 2.0)
            emit(step="dropme")
            sys.stdin.readline()
            try:
                q = robot.move_joints(np.zeros(6), 1.0, 2.0)
                time.sleep(0.5)  # a client stuck in a reconnect loop would stop the script meanwhile
                s = robot.status()
                emit(q=q.tolist(), reconnects=robot.reconnects, running=robot._ctrl.isProgramRunning(),
                     connected=s.connected, safety=str(s.safety), q_status=s.q_rad.tolist())
            except ConnectionLost as exc:
                emit(raised=str(exc))
            robot.close()
        """, host, stdin=True)
        assert next_json(proc) == {"step": "dropme"}
        moves = cell.move_count
        ctl.send_signal(signal.SIGUSR2)
        time.sleep(wait_s)
        proc.stdin.write("\n")
        proc.stdin.flush()
        (res,) = results(proc)
        assert "raised" not in res, res["raised"]  # the fake is back at once: reconnecting must work
        assert cell.move_count == moves + 1
        np.testing.assert_allclose(cell.actual_joints(), 0.0, atol=1e-12)
    assert res["reconnects"] == 1 and res["running"] and res["connected"] and res["safety"] == "normal"
    np.testing.assert_allclose(res["q"], 0.0, atol=1e-9)
    np.testing.assert_allclose(res["q_status"], 0.0, atol=1e-9)


def test_drop_mid_move_is_connection_lost_or_completion_then_moves_again(tmp_path: Path) -> None:
    """Drop halfway through a real-time move: ConnectionLost (arm at rest short of the target) or the move
    completed; either way the same robot object moves again and reads back the simulated arm."""
    with controller(f"{_NET}.32", tmp_path, time_scale=1.0) as (ctl, cell):
        proc = backend_client(f"""
            emit(step="moving")
            try:
                q = robot.move_joints(np.array({Q_TARGET}), 1.0, 2.0)
                emit(first="completed", q=q.tolist())
            except ConnectionLost as exc:
                emit(first=str(exc), q=robot.read_joints().tolist())
            q = robot.move_joints(np.array({Q_TARGET}), 3.0, 10.0)
            emit(q=q.tolist(), reconnects=robot.reconnects)
            robot.close()
        """, f"{_NET}.32")
        assert next_json(proc) == {"step": "moving"}
        time.sleep(0.6)
        assert cell.is_moving()
        ctl.send_signal(signal.SIGUSR2)
        first, second = results(proc)
        np.testing.assert_allclose(cell.actual_joints(), Q_TARGET, atol=1e-12)
    if first["first"] != "completed":
        assert first["first"].startswith(f"the connection to the UR controller at {_NET}.32 dropped during")
        assert "\n" not in first["first"] and not np.allclose(first["q"], Q_TARGET, atol=1e-3)
    assert second["reconnects"] == 1
    np.testing.assert_allclose(second["q"], Q_TARGET, atol=1e-9)


def test_after_connection_lost_connect_again_and_a_new_robot_move(tmp_path: Path) -> None:
    """Controller gone: ConnectionLost, the robot refuses to move; once it is back, connect() again moves,
    and so does a new URRobot in the same process."""
    host = f"{_NET}.33"
    with controller(host, tmp_path) as (ctl, _):
        proc = backend_client(f"""
            robot.move_joints(np.array({Q_TARGET}), 1.0, 2.0)
            emit(step="killme")
            sys.stdin.readline()
            try:
                robot.move_joints(np.zeros(6), 1.0, 2.0)
                emit(lost=None)
            except ConnectionLost as exc:
                emit(lost=str(exc))
            try:
                robot.read_joints()
            except DriverError as exc:
                emit(after=str(exc))
            emit(step="restartme")
            sys.stdin.readline()
            robot.connect()
            q1 = robot.move_joints(np.array({Q_TARGET}), 1.0, 2.0)
            robot.close()
            other = URRobot(HOST, robot.limits)
            other.connect()
            q2 = other.move_joints(np.zeros(6), 1.0, 2.0)
            other.close()
            emit(q1=q1.tolist(), q2=q2.tolist())
        """, host, stdin=True)
        assert next_json(proc) == {"step": "killme"}
        ctl.send_signal(signal.SIGTERM)
        ctl.wait(timeout=5)
        proc.stdin.write("\n")
        proc.stdin.flush()
        lost, after, restart = next_json(proc), next_json(proc), next_json(proc)
        assert restart == {"step": "restartme"}
        with controller(host, tmp_path) as (_, cell):
            proc.stdin.write("\n")
            proc.stdin.flush()
            (moved,) = results(proc)
            q_end = cell.actual_joints()
    assert lost["lost"].startswith(f"lost the connection to the UR controller at {host}")
    assert after["after"] == f"the UR robot at {host} is not connected: call connect() first"
    np.testing.assert_allclose(moved["q1"], Q_TARGET, atol=1e-9)
    np.testing.assert_allclose(moved["q2"], 0.0, atol=1e-9)
    np.testing.assert_allclose(q_end, 0.0, atol=1e-12)


# ---- read-only status, signal handling, the controller's own speed limit ---------------------------------

def test_robot_status_is_read_only_and_leaves_the_running_program_alone(tmp_path: Path) -> None:
    """`robot status` on a UR opens only RTDE receive: the program running on the controller keeps
    running (a control interface would replace it with its own script, and stop it on close)."""
    host = f"{_NET}.40"
    with controller(host, tmp_path) as _:
        with socket.create_connection((host, 30003), timeout=5) as s:  # "the operator's program"
            s.sendall(b"def rtde_control():\n  sync()\nend\n")
            deadline = time.monotonic() + 5
            while dashboard(host, "programState") != "PLAYING rtde_control" and time.monotonic() < deadline:
                time.sleep(0.05)
        assert dashboard(host, "programState") == "PLAYING rtde_control"
        proc = client("""
            from collector.services.hardware import robot_status
            print(json.dumps(robot_status("ur://" + HOST)), flush=True)
        """, host)
        (status,) = results(proc)
        assert dashboard(host, "programState") == "PLAYING rtde_control"
    assert status["connected"] and status["safety"] == "normal" and len(status["joints_deg"]) == 6


def test_controller_survives_a_burst_of_signals_and_ends_on_sigterm(tmp_path: Path) -> None:
    """Signal handlers only queue work (a handler taking a lock the main thread holds would deadlock)."""
    with controller(f"{_NET}.41", tmp_path) as (ctl, cell):
        for _ in range(300):
            ctl.send_signal(signal.SIGUSR2)
        ctl.send_signal(signal.SIGUSR1)
        deadline = time.monotonic() + 5
        while not cell.in_protective_stop and time.monotonic() < deadline:
            time.sleep(0.01)
        assert cell.in_protective_stop
        ctl.send_signal(signal.SIGTERM)
        assert ctl.wait(timeout=5) == 0


def test_controller_moves_no_faster_than_a_ur_joint_may() -> None:
    from drivers.sim.ur_controller import FakeURController, sim_move_time_s
    from drivers.ur.wire import UR_MAX_ACCEL_RAD_S2, UR_MAX_SPEED_RAD_S

    cell = Cell(CellConfig.default().replace(time_scale=1.0))
    ctl = FakeURController("127.0.0.1", cell)  # not started: no port is bound
    q = cell.actual_joints() + np.radians([90.0, 0, 0, 0, 0, 0])
    d = np.pi / 2
    # the UR's caps, stretched so that the smoothstep path of the cell peaks at no more than them
    v, a = UR_MAX_SPEED_RAD_S, UR_MAX_ACCEL_RAD_S2
    expected = max(d / v + v / a, 1.5 * d / v)
    assert expected == pytest.approx(sim_move_time_s(d, v, a))
    assert ctl.command_joints(q, 100.0, 1000.0) == pytest.approx(expected, rel=1e-9)
    cell.halt()
