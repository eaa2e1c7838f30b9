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
import struct
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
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
    """The fake controller in a subprocess and a Cell on the same shared state (the same arm). Its log
    (--verbose: protocol events) is proc.log afterwards, and printed: pytest shows it with a failure."""
    toml = tmp_path / "cell.toml"
    toml.write_text(f"[motion]\ntime_scale = {time_scale}\nsettle_s = 0.05\n")
    state = tmp_path / "cell.state"
    proc = subprocess.Popen(
        [sys.executable, "-m", "collector", "sim", "ur", "--host", host, "--cell", str(toml), "--state",
         str(state), "--version", version, "--verbose"],
        cwd=REPO, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    proc.log_lines = []  # the log so far, one line at a time as it comes (wait_logged waits on it)

    def read_log() -> None:
        for log_line in proc.stderr:
            proc.log_lines.append(log_line)

    reader = threading.Thread(target=read_log, daemon=True)
    reader.start()
    try:
        line = proc.stdout.readline()  # the ready line (or EOF if it failed)
        ready = line.startswith("ur_controller: ready")
        if not ready and proc.poll() is not None:
            reader.join(timeout=5)
        assert ready, "".join(proc.log_lines) if proc.poll() is not None else line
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
            proc.wait(timeout=5)
        reader.join(timeout=5)
        proc.log = "".join(proc.log_lines)
        print(f"---- controller {host} log ----\n{proc.log}")


def wait_logged(ctl: subprocess.Popen, text: str, after: int = 0, timeout_s: float = 20.0) -> None:
    """Wait until a controller log line from index `after` on contains text."""
    assert wait_until(lambda: any(text in s for s in ctl.log_lines[after:]), timeout_s), (
        f"the controller never logged {text!r}: {''.join(ctl.log_lines)}")


def wait_until(condition: Callable[[], object], timeout_s: float = 20.0) -> bool:
    """Poll condition() until it is true or a generous deadline passes: a test waits on events, not sleeps."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.002)
    return True


class RtdeStream:
    """A raw RTDE client in the test process (no ur-rtde here): every output package, in order."""

    _FMT = {"timestamp": "d", "runtime_state": "I", "actual_q": "6d", "actual_qd": "6d", "actual_qdd": "6d"}

    def __init__(self, host: str, names: list[str], frequency_hz: float = 500.0) -> None:
        self.names = names
        self.sock = socket.create_connection((host, 30004), timeout=10)
        self._send("V", struct.pack(">H", 2))
        self._recv()
        self._send("O", struct.pack(">d", frequency_hz) + ",".join(names).encode())
        self._recv()
        self._unpack = struct.Struct(">B" + "".join(self._FMT[n] for n in names)).unpack
        self._send("S")

    def _send(self, kind: str, payload: bytes = b"") -> None:
        self.sock.sendall(struct.pack(">HB", 3 + len(payload), ord(kind)) + payload)

    def _recv(self) -> tuple[str, bytes]:
        size, kind = struct.unpack(">HB", self.sock.recv(3, socket.MSG_WAITALL))
        return chr(kind), self.sock.recv(size - 3, socket.MSG_WAITALL) if size > 3 else b""

    def frame(self) -> dict[str, object]:
        """The next data package as name -> value (6-vectors as arrays)."""
        while (msg := self._recv())[0] != "U":
            pass
        values, out = list(self._unpack(msg[1])[1:]), {}
        for name in self.names:
            n = 6 if self._FMT[name] == "6d" else 1
            out[name] = np.array(values[:n]) if n > 1 else values[0]
            del values[:n]
        return out

    def until(self, condition: Callable[[dict], bool], timeout_s: float = 20.0) -> list[dict]:
        """Frames up to and including the first one meeting condition (AssertionError past the deadline)."""
        deadline, frames = time.monotonic() + timeout_s, []
        while time.monotonic() < deadline:
            frames.append(self.frame())
            if condition(frames[-1]):
                return frames
        raise AssertionError(f"no RTDE frame met the condition within {timeout_s} s: last {frames[-1:]}")

    def close(self) -> None:
        self.sock.close()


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
robot = URRobot(HOST, LIMITS, reconnect_timeout_s=RECONNECT_S)
robot.connect()
def emit(**kw):
    print(json.dumps(kw), flush=True)
"""


def backend_client(code: str, host: str, reconnect_timeout_s: float = 3.0, **kw: object) -> subprocess.Popen:
    """A client process that has connected a URRobot as `robot` before running `code`. A test whose
    reconnect must succeed gives it a generous reconnect_timeout_s: on a loaded machine a fresh control
    handshake can take seconds."""
    prelude = BACKEND_PRELUDE.replace("RECONNECT_S", repr(float(reconnect_timeout_s)))
    return client(prelude + textwrap.dedent(code), host, **kw)


def test_unmodified_client_moves_the_cell_5x(tmp_path: Path) -> None:
    """ur-rtde as shipped: handshake, sync and async moveJ, read-back, stopScript; the Cell moved."""
    with controller(f"{_NET}.20", tmp_path) as (_, cell):
        proc = client(f"""
            import rtde_control, rtde_receive
            r = rtde_receive.RTDEReceiveInterface(HOST)
            c = rtde_control.RTDEControlInterface(HOST)
            ok = c.moveJ({Q_TARGET}, 1.0, 1.4)
            deadline = time.monotonic() + 10  # the receive interface's next package shows the arm there
            while np.abs(np.subtract(r.getActualQ(), {Q_TARGET})).max() > 1e-9:
                if time.monotonic() > deadline:
                    break
                time.sleep(0.002)
            print(json.dumps(dict(ok=ok, q=r.getActualQ(), safety=r.getSafetyMode(), mode=r.getRobotMode(),
                                  pstop=r.isProtectiveStopped(), running=c.isProgramRunning())), flush=True)
            ok = c.moveJ([0.0] * 6, 1.0, 1.4, True)
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                if c.getAsyncOperationProgress() < 0 and max(map(abs, r.getActualQ())) < 1e-9:
                    break
                time.sleep(0.002)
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
        moves_before, q_home = cell.move_count, cell.actual_joints()
        assert next_json(proc) == {"step": "moving"}
        # the first move has reached the arm and is under way (seconds long at 1 rad/s): stop it there
        assert cell.wait_for_move(moves_before + 1, timeout_s=30)
        assert wait_until(lambda: np.abs(cell.actual_joints() - q_home).max() > 0.05)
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
            deadline = time.monotonic() + 20
            while r.isConnected() and time.monotonic() < deadline:
                time.sleep(0.002)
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
            for cmd in ("PolyscopeVersion", "get serial number", "get robot model", "is in remote control",
                        "stop", "bogus"):
                f.write(cmd + "\n")
                f.flush()
                replies[cmd] = f.readline().strip()
    assert replies["PolyscopeVersion"].startswith("URSoftware 5.11.0.")
    assert replies["get serial number"].isdigit() and replies["get robot model"] == "UR10"  # the ur10 cell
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
                # a dwell, not a wait: a client stuck in a reconnect loop would stop the script meanwhile
                time.sleep(0.5)
                s = robot.status()
                emit(q=q.tolist(), reconnects=robot.reconnects, running=robot._ctrl.isProgramRunning(),
                     connected=s.connected, safety=str(s.safety), q_status=s.q_rad.tolist())
            except ConnectionLost as exc:
                emit(raised=str(exc))
            robot.close()
        """, host, stdin=True, reconnect_timeout_s=15.0)
        assert next_json(proc) == {"step": "dropme"}
        moves, logged = cell.move_count, len(ctl.log_lines)
        ctl.send_signal(signal.SIGUSR2)
        wait_logged(ctl, "dropped", logged)  # idle: the links are down before the move is asked for
        time.sleep(wait_s)  # the scenario's delay between the drop and the next move, not a wait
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
        """, f"{_NET}.32", reconnect_timeout_s=15.0)
        moves_before, q_home = cell.move_count, cell.actual_joints()
        assert next_json(proc) == {"step": "moving"}
        assert cell.wait_for_move(moves_before + 1, timeout_s=30)
        assert wait_until(lambda: np.abs(cell.actual_joints() - q_home).max() > 0.05)
        assert cell.is_moving()  # seconds from the target at 1 rad/s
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
            assert wait_until(lambda: dashboard(host, "programState") == "PLAYING rtde_control")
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
        assert wait_until(lambda: cell.in_protective_stop)
        ctl.send_signal(signal.SIGTERM)
        assert ctl.wait(timeout=5) == 0


def test_controller_moves_no_faster_than_a_ur_joint_may() -> None:
    from drivers.sim.ur_controller import FakeURController, sim_move_time_s
    from drivers.ur.wire import UR_MAX_ACCEL_RAD_S2, UR_MAX_SPEED_RAD_S

    cell = Cell(CellConfig.default().replace(time_scale=1.0))
    ctl = FakeURController("127.0.0.1", cell)  # not started: no port is bound
    q = cell.actual_joints() + np.radians([90.0, 0, 0, 0, 0, 0])
    d = np.pi / 2
    v, a = UR_MAX_SPEED_RAD_S, UR_MAX_ACCEL_RAD_S2  # the UR's caps: the cell's trapezoid peaks at them
    expected = d / v + v / a
    assert expected == pytest.approx(sim_move_time_s(d, v, a))
    assert ctl.command_joints(q, 100.0, 1000.0) == pytest.approx(expected, rel=1e-9)
    cell.halt()


# ---- honesty: what it does not emulate it refuses; speeds are the profile's; a stop is a stop ------------

def test_real_time_commands_it_does_not_emulate_stop_the_program(tmp_path: Path) -> None:
    """servoJ and speedJ are not emulated: the program stops with a warning and the arm stays put, so the
    client sees a stopped program and False from then on, never a success without motion. ur-rtde returns
    True for the real-time command itself (it only sends it); only a new upload runs the program again."""
    host = f"{_NET}.42"
    with controller(host, tmp_path) as (ctl, cell):
        q0 = cell.actual_joints()
        proc = client(f"""
            import rtde_control
            c = rtde_control.RTDEControlInterface(HOST)
            def wait_running(running):
                deadline = time.monotonic() + 20
                while c.isProgramRunning() != running and time.monotonic() < deadline:
                    time.sleep(0.002)
                return c.isProgramRunning()
            def refused(call):
                sent = call()
                running = wait_running(False)
                return dict(sent=sent, running=running, again=call(), movej=c.moveJ({Q_TARGET}, 1.0, 1.4))
            servo = refused(lambda: c.servoJ({q0.tolist()}, 0.0, 0.0, 0.008, 0.1, 300))
            reuploaded = c.reuploadScript()
            running = wait_running(True)
            print(json.dumps(dict(servo=servo, reuploaded=reuploaded, running=running)), flush=True)
            speed = refused(lambda: c.speedJ([0.1] * 6, 0.5, 0.008))
            print(json.dumps(dict(speed=speed)), flush=True)
            c.disconnect()
        """, host)
        first, second = results(proc)
        moves, q_end = cell.move_count, cell.actual_joints()
    log = ctl.log
    refused = {"sent": True, "running": False, "again": False, "movej": False}
    assert first == {"servo": refused, "reuploaded": True, "running": True}
    assert second == {"speed": refused}
    assert moves == 0
    np.testing.assert_array_equal(q_end, q0)
    assert "real-time control-script command 11 is not emulated: program stopped" in log  # servoJ
    assert "real-time control-script command 9 is not emulated: program stopped" in log  # speedJ


def test_actual_qd_is_the_derivative_of_actual_q_and_cruises_at_the_commanded_speed(tmp_path: Path) -> None:
    """Consecutive RTDE frames of a moveJ: the finite difference of actual_q is the mean of the two
    actual_qd (exactly within a phase of the trapezoid), the farthest joint cruises at exactly the
    commanded speed and ramps at exactly the commanded acceleration, whatever the machine's load."""
    host = f"{_NET}.43"
    step, v, a = np.array([0.6, -0.3, 0.2, 0.1, -0.45, 0.5]), 1.0, 4.0  # 0.25 s ramps, 0.35 s cruise
    target = np.array(Q_TARGET) + step
    with controller(host, tmp_path, time_scale=1.0) as (_, cell):
        cell.set_joints(np.array(Q_TARGET))
        stream = RtdeStream(host, ["timestamp", "actual_q", "actual_qd", "actual_qdd"])
        try:
            proc = client(f"""
                import rtde_control
                c = rtde_control.RTDEControlInterface(HOST)
                print(json.dumps(dict(ok=c.moveJ({target.tolist()}, {v}, {a}))), flush=True)
                c.stopScript()
                c.disconnect()
            """, host)
            frames = stream.until(lambda f: np.abs(f["actual_q"] - target).max() < 1e-12
                                  and not f["actual_qd"].any(), timeout_s=40)
        finally:
            stream.close()
        (res,) = results(proc)
    assert res == {"ok": True}
    t = np.array([f["timestamp"] for f in frames])
    q, qd, qdd = (np.array([f[k] for f in frames]) for k in ("actual_q", "actual_qd", "actual_qdd"))
    moving = np.abs(qd).max(axis=1) > 0
    assert moving.sum() >= 20, moving.sum()
    np.testing.assert_allclose(qd[moving], np.outer(qd[moving, 0] / step[0], step), atol=1e-12)
    dt = np.diff(t)
    ok = (dt > 0) & (moving[1:] | moving[:-1])
    fd = np.diff(q, axis=0)[ok] / dt[ok, None]
    mean_qd = (qd[1:] + qd[:-1])[ok] / 2
    # with a ramp's corner between two frames the two differ by at most a dt / 2; within a phase, not at all
    bound = (a * np.abs(step) / step.max())[None] * dt[ok, None] / 2 + 1e-9
    assert np.all(np.abs(fd - mean_qd) <= bound)
    same_phase = (qdd[1:, 0] == qdd[:-1, 0])[ok]
    assert same_phase.sum() >= 10
    np.testing.assert_allclose(fd[same_phase], mean_qd[same_phase], atol=1e-7)
    cruise = moving & (qdd[:, 0] == 0.0)
    assert cruise.sum() >= 3, cruise.sum()
    np.testing.assert_allclose(qd[cruise, 0], v, rtol=1e-12)
    assert np.abs(qd[:, 0]).max() <= v * (1 + 1e-12)
    np.testing.assert_allclose(np.abs(qdd[moving & ~cruise, 0]), a, rtol=1e-12)


def test_dashboard_stop_ends_the_program_at_rest_and_mid_move(tmp_path: Path) -> None:
    """`stop` as on a 5.x controller: runtime_state (read over RTDE) goes to STOPPED; mid-move the arm
    brakes along its path at its move's acceleration and comes to rest short of the target; nothing starts
    the program again until the client uploads its script again, and a move meanwhile is refused."""
    host = f"{_NET}.44"
    playing, stopped = 2, 1
    with controller(host, tmp_path, time_scale=1.0) as (_, cell):
        stream = RtdeStream(host, ["timestamp", "runtime_state", "actual_q", "actual_qd", "actual_qdd"])
        proc = client(f"""
            import rtde_control
            c = rtde_control.RTDEControlInterface(HOST)
            def emit(**kw):
                print(json.dumps(kw), flush=True)
            emit(step="idle", running=c.isProgramRunning())
            sys.stdin.readline()
            emit(movej=c.moveJ({Q_TARGET}, 1.0, 1.4), running=c.isProgramRunning())
            reuploaded = c.reuploadScript()
            deadline = time.monotonic() + 20
            while not c.isProgramRunning() and time.monotonic() < deadline:
                time.sleep(0.002)
            emit(step="moving", reuploaded=reuploaded, movej=c.moveJ({Q_TARGET}, 1.0, 1.4, True))
            sys.stdin.readline()
            emit(movej=c.moveJ([0.0] * 6, 1.0, 1.4), running=c.isProgramRunning())
            c.disconnect()
        """, host, stdin=True, timeout_s=60)
        try:
            # at rest
            assert next_json(proc) == {"step": "idle", "running": True}
            stream.until(lambda f: f["runtime_state"] == playing)
            q_home = cell.actual_joints()
            assert dashboard(host, "stop") == "Stopped"
            stream.until(lambda f: f["runtime_state"] == stopped)
            after = [stream.frame() for _ in range(50)]
            assert all(f["runtime_state"] == stopped and not f["actual_qd"].any() for f in after)
            np.testing.assert_array_equal(after[-1]["actual_q"], q_home)
            proc.stdin.write("\n")
            proc.stdin.flush()
            assert next_json(proc) == {"movej": False, "running": False}
            assert cell.move_count == 0
            # mid-move: joint 1 has 3.2 rad to go at 1 rad/s; stop it while it cruises
            assert next_json(proc) == {"step": "moving", "reuploaded": True, "movej": True}
            stream.until(lambda f: abs(f["actual_qd"][0]) >= 1.0 - 1e-9 and f["runtime_state"] == playing)
            assert dashboard(host, "stop") == "Stopped"
            frames = stream.until(lambda f: f["runtime_state"] == stopped and not f["actual_qd"].any())
            after = [stream.frame() for _ in range(50)]
            proc.stdin.write("\n")
            proc.stdin.flush()
            refused = next_json(proc)
        finally:
            stream.close()
        assert results(proc) == []  # the client ended cleanly
        moves, q_end = cell.move_count, cell.actual_joints()
    speed = np.array([abs(f["actual_qd"][0]) for f in frames])
    braking = (speed > 0) & (speed < 1.0 - 1e-9)
    assert braking.sum() >= 5, braking.sum()  # ~0.7 s of braking at 1.4 rad/s^2
    assert np.all(np.diff(speed[np.argmax(speed < 1.0 - 1e-9):]) <= 0)  # slowing down all the way
    np.testing.assert_allclose([abs(f["actual_qdd"][0]) for f in np.array(frames)[braking]], 1.4, rtol=1e-12)
    q_rest = frames[-1]["actual_q"]
    assert not np.allclose(q_rest, Q_TARGET, atol=1e-3)  # came to rest short of the target
    assert all(f["runtime_state"] == stopped and not f["actual_qd"].any() for f in after)
    np.testing.assert_array_equal(after[-1]["actual_q"], q_rest)
    assert refused == {"movej": False, "running": False}
    assert moves == 1  # the refused move never reached the arm
    np.testing.assert_array_equal(q_end, q_rest)


@pytest.mark.parametrize("model, answer", [("ur10", "UR10"), ("ur10e", "UR10"), ("ur5e", "UR5")])
def test_dashboard_answers_the_cells_robot_model(model: str, answer: str) -> None:
    """`get robot model` is the family name, as the real dashboard server answers (no 'e' on e-Series)."""
    from drivers.sim.ur_controller import SERIAL_NUMBER, FakeURController, _DashboardSession

    ctl = FakeURController("127.0.0.1", Cell(CellConfig.default().replace(model=model)))  # no port bound
    session = _DashboardSession(ctl, None)
    assert session.reply("get robot model") == answer
    assert session.reply("get serial number") == SERIAL_NUMBER


def test_ur_robot_model_names() -> None:
    from drivers.sim.ur_controller import ur_robot_model

    assert [ur_robot_model(n) for n in ("ur3", "UR16e", "cell_ur20_v2", "kuka-lwr4p", "tour10", "ur")] == [
        "UR3", "UR16", "UR20", None, None, None]
