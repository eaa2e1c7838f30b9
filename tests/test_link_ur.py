"""Issue 7 on the UR link: never hang, never move without a real confirmation, stop the arm on every way out.

Real clients against the loopback fake controller, each side in its own process, every process bounded by a
timeout; the test reads the simulated arm itself through the Cell's shared state file. Each test asserts the
bound it checks and waits no longer than it (plus process start-up).
"""

from __future__ import annotations

import json
import os
import pty
import signal
import socket
import struct
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from collector import cli
from drivers.base import DriverError
from drivers.guard import is_loopback
from drivers.sim.cell import Cell, CellConfig
from drivers.ur.url import parse_url as parse_ur_url

pytestmark = [pytest.mark.sim, pytest.mark.timeout(60)]
REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}
_NET = f"127.{10 + os.getpid() % 240}.1"  # test_ur_sim.py uses 127.X.0.N: no clash between the two files
HOME_DEG = [-178.0, -67.0, 75.0, -13.0, 83.0, 0.0]  # the shipped cell's start joints
FAR_DEG = [-118.0, -67.0, 75.0, -13.0, 83.0, 0.0]  # 60 deg away on joint 1: 6 s at 10 deg/s


@contextmanager
def controller(host: str, tmp_path: Path, version: str = "5.11.0", time_scale: float = 1.0
               ) -> Iterator[tuple[subprocess.Popen, Cell]]:
    """The fake controller in a subprocess and a Cell on the same shared state (the same arm)."""
    toml = tmp_path / f"cell-{host}.toml"
    toml.write_text(f"[robot]\nhome_deg = {HOME_DEG}\n[motion]\ntime_scale = {time_scale}\nsettle_s = 0.02\n")
    state = tmp_path / f"cell-{host}.state"
    proc = subprocess.Popen(
        [sys.executable, "-m", "collector", "sim", "ur", "--host", host, "--cell", str(toml), "--state",
         str(state), "--version", version], cwd=REPO, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True)
    cell = None
    try:
        line = proc.stdout.readline()
        why = proc.stderr.read() if proc.poll() is not None else line
        assert line.startswith("ur_controller: ready"), why
        cell = Cell(CellConfig.load(toml), shared_state=state)
        yield proc, cell
    finally:
        if cell is not None:
            cell.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGCONT)
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def localcal(*args: str, timeout_s: float = 30.0, **kw: object) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "collector", *args], cwd=REPO, env=ENV, capture_output=True,
                          text=True, timeout=timeout_s, **kw)


def start_localcal(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "collector", *args], cwd=REPO, env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            stdin=subprocess.DEVNULL)


PRELUDE = """
import json, sys, time
import numpy as np
from drivers.base import MotionLimits, ProtectiveStop, ConnectionLost, DriverError, MotionRejected
from drivers.ur.robot import URRobot
HOST = sys.argv[1]
def emit(**kw):
    print(json.dumps(kw), flush=True)
"""


def python(code: str, host: str) -> subprocess.Popen:
    """A Python client, started directly (no `timeout` wrapper: the tests signal this very process)."""
    return subprocess.Popen([sys.executable, "-c", PRELUDE + textwrap.dedent(code), host], cwd=REPO, env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            stdin=subprocess.DEVNULL)


def finish(proc: subprocess.Popen, timeout_s: float = 30.0) -> tuple[list[dict], str, int]:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=5)
    return [json.loads(s) for s in out.splitlines() if s.startswith("{")], err, proc.returncode


def wait_until(cond, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"timed out after {timeout_s} s waiting for {what}"
        time.sleep(0.01)


def moved_deg(cell: Cell) -> float:
    """How far joint 1 has gone from HOME_DEG (deg): a move under way, seen on the arm itself."""
    return abs(float(np.degrees(cell.actual_joints()[0])) - HOME_DEG[0])


def workers_of(host: str) -> list[int]:
    """Pids of ur-rtde worker processes (drivers.ur.worker.worker_main) talking to host."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if any(b"worker_main" in c for c in cmd) and host.encode() in cmd:
                pids.append(int(d.name))
    return pids


@contextmanager
def deaf_listener(host: str) -> Iterator[list[socket.socket]]:
    """Something on host:30004 that accepts and never answers; yields the connections it accepted."""
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind((host, 30004))
    srv.listen(8)
    accepted: list[socket.socket] = []

    def serve() -> None:
        while True:
            try:
                accepted.append(srv.accept()[0])
            except OSError:
                return

    threading.Thread(target=serve, daemon=True).start()
    try:
        yield accepted
    finally:
        srv.shutdown(socket.SHUT_RDWR)  # wakes the accept() above, so the port is free at once
        srv.close()
        for c in accepted:
            c.close()


# ---- safety: confirmation, checks before connecting, no false success ------------------------------------

def test_a_piped_yes_is_not_a_confirmation() -> None:
    """`echo y | localcal robot move ur://10.255.255.1 ...`: refused at once, nothing connected (a connect
    to that unroutable address would take the whole timeout)."""
    t = time.monotonic()
    res = localcal("robot", "move", "ur://10.255.255.1", "--joints", "0,0,0,0,0,0", input="y\n")
    assert res.returncode == 2 and time.monotonic() - t < 15
    assert res.stderr.strip().splitlines() == [
        "localcal: error: refusing to move the real robot at 10.255.255.1: stdin is not a terminal, so only "
        "--yes confirms (a piped answer is not a confirmation)"]


@pytest.mark.parametrize("answer", [b"n\n", b"\x04"], ids=["no", "end-of-input"])
def test_declining_on_a_terminal_is_exit_1_for_no_and_for_end_of_input(answer: bytes) -> None:
    """On a terminal the prompt is asked; 'n' and end of input (Ctrl-D) both decline: exit 1, nothing
    connected (the unroutable address would hang a connect)."""
    master, slave = pty.openpty()
    os.write(master, answer)  # waits in the terminal until the prompt reads it
    try:
        res = subprocess.run([sys.executable, "-m", "collector", "robot", "move", "ur://10.255.255.1",
                              "--joints", "0,0,0,0,0,0"], cwd=REPO, env=ENV, stdin=slave, capture_output=True,
                             text=True, timeout=20)
    finally:
        os.close(slave)
        os.close(master)
    assert "Move the REAL robot at 10.255.255.1" in res.stdout
    assert res.returncode == 1 and res.stderr.strip().splitlines()[-1] == "localcal: aborted"


@pytest.mark.parametrize("extra, message", [
    (["--speed-deg-s", "45"], "speed 45.000 deg/s is over the cap of 30.000 deg/s"),
    (["--speed-deg-s", "1e-300"], "speed 1e-300 deg/s is under the minimum of 0.1 deg/s"),
    (["--accel-deg-s2", "0.01"], "acceleration 0.01 deg/s^2 is under the minimum of 0.1 deg/s^2"),
    (["--model", "ur10", "--joints", "0,0,400,0,0,0"], "joint 3 (joint3) target 400.000 deg is outside"),
], ids=["speed-cap", "speed-min", "accel-min", "limits"])
def test_a_refused_move_opens_no_connection(capsys: pytest.CaptureFixture, extra: list[str],
                                            message: str) -> None:
    host = f"{_NET}.10"
    args = ["robot", "move", f"ur://{host}:connect_timeout_s=1", "--joints", "0,0,0,0,0,0", *extra]
    if "--joints" in extra:
        args = args[:3] + extra
    with deaf_listener(host) as accepted, pytest.raises(SystemExit) as exc:
        cli.main(args)
    err = capsys.readouterr().err
    assert exc.value.code == 2 and message in err and err.count("\n") == 1, err
    assert accepted == []  # not even a TCP connection, so no script upload and no stopScript


@pytest.mark.parametrize("option, message", [
    ("arrive_tol_rad=10", "arrive_tol_rad=10 in 'ur://127.0.0.1:arrive_tol_rad=10' is outside [1e-05, 0.01]"),
    ("frequency=0", "outside [1, 500] or -1 (default)"),
    ("connect_timeout_s=0", "outside [0.5, 120]"),
    ("reconnect_timeout_s=nan", "is not a number"),
])
def test_url_options_are_range_checked(option: str, message: str) -> None:
    with pytest.raises(DriverError) as err:
        parse_ur_url(f"ur://127.0.0.1:{option}")
    assert message in str(err.value)


def test_ipv6_literals_in_brackets() -> None:
    assert parse_ur_url("ur://[::1]:frequency=125,arrive_tol_rad=0.001") == (
        "::1", {"frequency": 125, "arrive_tol_rad": 0.001})
    assert parse_ur_url("ur://[fd00::10]") == ("fd00::10", {})
    assert is_loopback("::1") and not is_loopback("fd00::10")
    with pytest.raises(DriverError, match="not an IPv6 address"):
        parse_ur_url("ur://[fd00::zz]")
    with pytest.raises(DriverError, match="in brackets"):
        parse_ur_url("ur://[::1")


# ---- no hang, ever ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("command", ["status", "move"])
def test_a_listener_that_never_answers_is_an_error_within_the_connect_bound(command: str) -> None:
    host = f"{_NET}.11"
    extra = ["--joints", ",".join(map(str, HOME_DEG))] if command == "move" else []
    with deaf_listener(host):
        t = time.monotonic()
        res = localcal("robot", command, f"ur://{host}:connect_timeout_s=1", *extra, timeout_s=20)
        took = time.monotonic() - t
    assert res.returncode == 2 and took < 1 + 5  # the bound, plus interpreter start-up
    assert res.stderr.strip().splitlines() == [
        f"localcal: error: the UR controller at {host} (RTDE port 30004) did not answer the RTDE handshake "
        "within 1 s (frozen, busy, or not a UR controller)"]


def test_a_controller_frozen_mid_move_is_connection_lost_within_its_bound(tmp_path: Path) -> None:
    """SIGSTOP to the controller mid-move: no new data for stale_s (1 s), then reconnecting fails within
    reconnect_timeout_s (1.5 s): ConnectionLost, one line, well before any move timeout."""
    host = f"{_NET}.12"
    with controller(host, tmp_path) as (ctl, cell):
        proc = python(f"""
            robot = URRobot(HOST, MotionLimits(np.full(6, -7.0), np.full(6, 7.0), 1.0, 2.0),
                            reconnect_timeout_s=1.5)
            robot.connect()
            emit(step="moving")
            t = time.monotonic()
            try:
                robot.move_joints(np.radians({FAR_DEG}), 0.2, 0.5)
                emit(raised=None)
            except ConnectionLost as exc:
                emit(raised=str(exc), after_s=time.monotonic() - t)
            robot.close()
        """, host)
        wait_until(lambda: moved_deg(cell) > 1.0, 15, "the arm to move 1 deg")
        ctl.send_signal(signal.SIGSTOP)
        lines, err, code = finish(proc, timeout_s=30)
        ctl.send_signal(signal.SIGCONT)
    assert code == 0 and len(lines) == 2, (lines, err)
    res = lines[1]
    bound = 1.0 + 1.5 + 2 * 2.0 + 1.0  # stale_s + reconnect_timeout_s + two call bounds + margin
    assert res["after_s"] < bound, res
    assert res["raised"].startswith(f"lost the connection to the UR controller at {host} and could not "
                                    "reconnect within 1.5 s") and "\n" not in res["raised"]


def test_the_wait_for_arrival_is_bounded_by_the_move_time_estimate(tmp_path: Path) -> None:
    """An arm 20x slower than commanded (time_scale 20): the move ends after 1.5 x estimate + 2 s with a
    stop and an error naming both figures, not after the 60 s default timeout."""
    host = f"{_NET}.13"
    with controller(host, tmp_path, time_scale=20.0) as (_, cell):
        proc = python(f"""
            robot = URRobot(HOST, MotionLimits(np.full(6, -7.0), np.full(6, 7.0), 1.0, 2.0))
            robot.connect()
            q = np.radians({HOME_DEG}) + np.array([0.3, 0, 0, 0, 0, 0])
            t = time.monotonic()
            try:
                robot.move_joints(q, 1.0, 2.0)
                emit(raised=None)
            except DriverError as exc:
                emit(raised=str(exc), after_s=time.monotonic() - t)
            robot.close()
        """, host)
        (res, ), err, code = finish(proc)
        assert not cell.is_moving()  # it was stopped
        q_end = cell.actual_joints()
    estimate = 2.0 * np.sqrt(0.3 / 2.0)  # triangular profile: 0.775 s
    bound = 1.5 * estimate + 2.0
    assert code == 0, err
    want = f"did not reach the target within {bound:.3g} s (move time estimate {estimate:.3g} s"
    assert want in res["raised"]
    assert bound - 0.1 < res["after_s"] < bound + 1.0
    assert 0 < q_end[0] - np.radians(HOME_DEG[0]) < 0.3 - 1e-3  # stopped short


# ---- every way out stops the arm ---------------------------------------------------------------------------

@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_sigterm_and_sighup_stop_the_arm(tmp_path: Path, sig: signal.Signals) -> None:
    host = f"{_NET}.{14 + (sig == signal.SIGHUP)}"
    with controller(host, tmp_path) as (_, cell):
        proc = start_localcal("robot", "move", f"ur://{host}", "--joints", ",".join(map(str, FAR_DEG)),
                              "--speed-deg-s", "10")
        try:
            wait_until(lambda: moved_deg(cell) > 5.0, 15, "the arm to move 5 deg")
            proc.send_signal(sig)
            t = time.monotonic()
            out, err = proc.communicate(timeout=10)
            exited_s = time.monotonic() - t
        finally:
            if proc.poll() is None:
                proc.kill()
        wait_until(lambda: not cell.is_moving(), 0.5, "the arm to stop after the exit")
        q_end = np.degrees(cell.actual_joints())
    assert proc.returncode == 128 + sig and exited_s < 5
    (line,) = err.strip().splitlines()
    assert line.startswith(f"localcal: error: stopped by {sig.name}: the arm was stopped: read back at rest "
                           "at joints_deg "), line
    np.testing.assert_allclose([float(v) for v in line.rsplit("joints_deg ", 1)[1].split(",")], q_end,
                               atol=1e-3)  # what it says is what the arm is
    assert HOME_DEG[0] + 1 < q_end[0] < FAR_DEG[0] - 1  # stopped mid-way, not finished


def test_sigkill_of_the_client_the_worker_stops_the_arm(tmp_path: Path) -> None:
    """SIGKILL cannot be caught: the control worker sees its parent die (PR_SET_PDEATHSIG, or EOF on its
    socket), sends stopJ and ends; no worker is left behind."""
    host = f"{_NET}.16"
    with controller(host, tmp_path) as (_, cell):
        proc = python(f"""
            robot = URRobot(HOST, MotionLimits(np.full(6, -7.0), np.full(6, 7.0), 1.0, 2.0))
            robot.connect()
            emit(step="moving")
            robot.move_joints(np.radians({FAR_DEG}), 0.2, 0.5)
            emit(step="arrived")
        """, host)
        try:
            wait_until(lambda: moved_deg(cell) > 5.0, 15, "the arm to move 5 deg")
            proc.kill()
            proc.wait(timeout=5)
            wait_until(lambda: not cell.is_moving(), 3.0, "the worker to stop the arm")
        finally:
            finish(proc)
        q_end = np.degrees(cell.actual_joints())
        wait_until(lambda: not workers_of(host), 5, "the workers to end")
    assert HOME_DEG[0] + 1 < q_end[0] < FAR_DEG[0] - 1


# ---- 10.x, concurrent clients, refusals, messages ----------------------------------------------------------

def test_10x_moves_again_and_its_program_is_left_running(tmp_path: Path) -> None:
    host = f"{_NET}.17"
    with controller(host, tmp_path, version="10.7.0", time_scale=0.0) as (_, cell):
        runs = [localcal("robot", "move", f"ur://{host}", "--joints", ",".join(map(str, q)))
                for q in (FAR_DEG, HOME_DEG)]
        state = rtde_runtime_state(host)
        np.testing.assert_allclose(np.degrees(cell.actual_joints()), HOME_DEG, atol=1e-6)
    for res in runs:
        assert res.returncode == 0, res.stderr
        assert "controller PolyScope X: its control program was left running (PLAYING)" in res.stdout
        assert "(every joint within 0.0573 deg of the target)" in res.stdout
        assert res.stderr == ""  # nothing of ur-rtde's own output on the terminal
    assert state == 2  # PLAYING: the next client can use it


def test_a_second_control_client_is_refused_clearly(tmp_path: Path) -> None:
    host = f"{_NET}.18"
    done = tmp_path / "second-done"  # the first client keeps control until the second one has ended
    with controller(host, tmp_path) as (_, cell):
        first = python(f"""
            from pathlib import Path
            robot = URRobot(HOST, MotionLimits(np.full(6, -7.0), np.full(6, 7.0), 1.0, 2.0))
            robot.connect()
            q = robot.move_joints(np.radians({FAR_DEG}), 0.5, 1.0)
            emit(q=q.tolist())
            while not Path({str(done)!r}).exists():
                time.sleep(0.01)
            robot.close()
            emit(controller=robot.controller_state())
        """, host)
        try:
            wait_until(cell.is_moving, 15, "the first move")
            second = localcal("robot", "move", f"ur://{host}", "--joints", ",".join(map(str, HOME_DEG)))
        finally:
            done.touch()
        (moved, state), err, code = finish(first)
    assert code == 0, err
    assert second.returncode == 2 and second.stderr.strip().splitlines() == [
        f"localcal: error: another client already controls the UR controller at {host} (its RTDE input "
        "registers are in use): one control client at a time; end the other one first"]
    np.testing.assert_allclose(np.degrees(moved["q"]), FAR_DEG, atol=0.06)  # the first one arrived
    assert state["controller"].startswith("localcal's rtde_control script was stopped")


def test_a_target_the_controller_refuses_is_reported_as_refused(tmp_path: Path) -> None:
    """Limits wider than the controller's (+-360 deg): the controller stops its script on the target; the
    backend says so (not "control script not running"), and the next legal move works."""
    host = f"{_NET}.19"
    with controller(host, tmp_path, time_scale=0.0) as (_, cell):
        proc = python(f"""
            robot = URRobot(HOST, MotionLimits(np.full(6, -9.0), np.full(6, 9.0), 1.0, 2.0))
            robot.connect()
            try:
                robot.move_joints(np.array([7.0, -1.2, 1.3, -0.2, 1.4, 0.0]), 1.0, 2.0)
            except MotionRejected as exc:
                emit(raised=str(exc))
            q = robot.move_joints(np.radians({FAR_DEG}), 1.0, 2.0)
            emit(q=q.tolist())
            robot.close()
        """, host)
        (refused, moved), err, code = finish(proc)
        moves = cell.move_count
    assert code == 0, err
    assert refused["raised"] == (
        f"the UR controller at {host} refused the move to [401.070, -68.755, 74.485, -11.459, 80.214, 0.000] "
        "deg: its control script stopped on the command (a target it cannot reach or outside its own "
        "limits); the script is uploaded again at the next move")
    np.testing.assert_allclose(np.degrees(moved["q"]), FAR_DEG, atol=1e-6)
    assert moves == 1  # only the legal move reached the arm


def test_on_10x_a_stopped_control_program_is_named_not_reconnected(tmp_path: Path) -> None:
    """PolyScope X runs the operator's program: after the controller refused a target it stays stopped, and
    the next connect says so (instead of 8 s of "lost the connection ... check the cable")."""
    host = f"{_NET}.22"
    with controller(host, tmp_path, version="10.7.0", time_scale=0.0):
        proc = python("""
            robot = URRobot(HOST, MotionLimits(np.full(6, -9.0), np.full(6, 9.0), 1.0, 2.0))
            robot.connect()
            try:
                robot.move_joints(np.array([7.0, -1.2, 1.3, -0.2, 1.4, 0.0]), 1.0, 2.0)
            except MotionRejected as exc:
                emit(raised=str(exc))
            robot.close()
            t = time.monotonic()
            try:
                robot.connect()
            except DriverError as exc:
                emit(connect=str(exc), after_s=time.monotonic() - t)
        """, host)
        (refused, again), err, code = finish(proc)
    assert code == 0, err
    assert refused["raised"].endswith("start the control program on the pendant again")
    assert again["connect"] == (f"the control program on the PolyScope X controller at {host} is not running "
                                "(runtime state STOPPED): start it on the pendant, then connect again")
    assert again["after_s"] < 3


# ---- the fake controller as faithful as these tests need ------------------------------------------------

def test_movel_is_not_a_false_success(tmp_path: Path) -> None:
    """The fake does not emulate moveL: it stops the program (moveL returns False), it never says True."""
    host = f"{_NET}.20"
    with controller(host, tmp_path, time_scale=0.0) as (_, cell):
        proc = python("""
            import rtde_control, rtde_receive
            r = rtde_receive.RTDEReceiveInterface(HOST)
            c = rtde_control.RTDEControlInterface(HOST)
            pose = r.getActualTCPPose()
            pose[2] += 0.05
            ok = c.moveL(pose, 0.1, 0.2)
            emit(ok=ok, running=c.isProgramRunning())
            c.disconnect(); r.disconnect()
        """, host)
        (res,), err, code = finish(proc)
        moves = cell.move_count
    assert code == 0, err
    assert res == {"ok": False, "running": False} and moves == 0


def rtde_runtime_state(host: str) -> int:
    """runtime_state from the first RTDE data package of a raw client (no ur-rtde in this process)."""
    with socket.create_connection((host, 30004), timeout=5) as s:
        def send(kind: str, payload: bytes = b"") -> None:
            s.sendall(struct.pack(">HB", 3 + len(payload), ord(kind)) + payload)

        def recv() -> tuple[str, bytes]:
            size, kind = struct.unpack(">HB", s.recv(3, socket.MSG_WAITALL))
            return chr(kind), s.recv(size - 3, socket.MSG_WAITALL) if size > 3 else b""

        send("V", struct.pack(">H", 2))
        recv()
        send("O", struct.pack(">d", 125.0) + b"runtime_state")
        recv()
        send("S")
        while (msg := recv())[0] != "U":
            pass
        return struct.unpack(">BI", msg[1][:5])[1]


def test_10x_program_runs_when_the_ready_line_is_printed(tmp_path: Path) -> None:
    with controller(f"{_NET}.21", tmp_path, version="10.7.0", time_scale=0.0):
        assert rtde_runtime_state(f"{_NET}.21") == 2  # PLAYING in the very first package


def test_peak_joint_speed_and_acceleration_stay_within_the_commanded_ones() -> None:
    from drivers.sim.ur_controller import FakeURController, sim_move_time_s

    cell = Cell(CellConfig.default().replace(time_scale=1.0))
    ctl = FakeURController("127.0.0.1", cell)  # not started: no port is bound
    v, a, d = 1.0, 4.0, 0.6
    q0 = cell.actual_joints()
    duration = ctl.command_joints(q0 + np.array([d, 0, 0, 0, 0, 0]), v, a)
    assert duration == pytest.approx(sim_move_time_s(d, v, a), rel=1e-6)
    t0 = time.monotonic()
    speed, accel = [], []
    while time.monotonic() < t0 + duration + 0.02:  # the cell's exact derivatives, whatever the load
        _, _, qd, qdd = cell.motion_state()
        speed.append(qd[0])
        accel.append(qdd[0])
        time.sleep(0.001)
    assert 0.8 * v < np.abs(speed).max() <= v * (1 + 1e-12)
    assert np.abs(accel).max() <= a * (1 + 1e-12)
    # the controller's own cap, whatever it is sent
    from drivers.ur.wire import UR_MAX_ACCEL_RAD_S2, UR_MAX_SPEED_RAD_S

    q1 = cell.target_joints() + np.radians([90.0, 0, 0, 0, 0, 0])
    cell.halt()
    assert ctl.command_joints(q1, 100.0, 1000.0) == pytest.approx(
        sim_move_time_s(np.pi / 2, UR_MAX_SPEED_RAD_S, UR_MAX_ACCEL_RAD_S2), rel=1e-3)
    cell.halt()


# ---- a program Stop at the controller is an operator stop (issue 14) -------------------------------------

def _program_state(host: str) -> str:
    from helpers import dashboard

    return dashboard(host, "programState")


def test_a_dashboard_stop_at_rest_is_program_stopped_and_nothing_is_uploaded_again(tmp_path: Path) -> None:
    host = f"{_NET}.23"
    go = tmp_path / "go"
    with controller(host, tmp_path, time_scale=0.0) as (_, cell):
        proc = python(f"""
            from pathlib import Path
            from drivers.base import ProgramStopped
            robot = URRobot(HOST, MotionLimits(np.full(6, -7.0), np.full(6, 7.0), 1.0, 2.0))
            robot.connect()
            robot.move_joints(np.radians({FAR_DEG}), 1.0, 2.0)
            emit(step="moved")
            while not Path({str(go)!r}).exists():
                time.sleep(0.01)
            for _ in range(2):
                try:
                    robot.move_joints(np.radians({HOME_DEG}), 1.0, 2.0)
                    emit(raised=None)
                except ProgramStopped as exc:
                    emit(raised=str(exc), reconnects=robot.reconnects)
            robot.close()
        """, host)
        try:
            assert json.loads(proc.stdout.readline()) == {"step": "moved"}
            from helpers import dashboard

            assert dashboard(host, "stop") == "Stopped"
            go.touch()
            lines, err, code = finish(proc)
        finally:
            finish(proc)
        state = _program_state(host)
        moves = cell.move_count
        q_end = np.degrees(cell.actual_joints())
    assert code == 0, err
    want = (f"the program on the UR controller at {host} was stopped at the controller (pendant or dashboard "
            "Stop), not by localcal: an operator stop; check the cell, then go on with --resume")
    assert lines == [{"raised": want, "reconnects": 0}] * 2
    assert state == "STOPPED rtde_control" and moves == 1  # no script uploaded again, the arm never moved
    np.testing.assert_allclose(q_end, FAR_DEG, atol=1e-6)


def test_a_dashboard_stop_mid_move_is_program_stopped_not_a_dropped_link(tmp_path: Path) -> None:
    host = f"{_NET}.24"
    with controller(host, tmp_path) as (_, cell):
        proc = python(f"""
            from drivers.base import ProgramStopped
            robot = URRobot(HOST, MotionLimits(np.full(6, -7.0), np.full(6, 7.0), 1.0, 2.0))
            robot.connect()
            t = None
            try:
                robot.move_joints(np.radians({FAR_DEG}), 0.2, 0.5)
                emit(raised=None)
            except ProgramStopped as exc:
                emit(raised=str(exc), reconnects=robot.reconnects)
            robot.close()
        """, host)
        try:
            q0 = cell.actual_joints()
            wait_until(lambda: abs(cell.actual_joints()[0] - q0[0]) > np.radians(2.0), 15, "the arm to move")
            from helpers import dashboard

            assert dashboard(host, "stop") == "Stopped"
            lines, err, code = finish(proc)
        finally:
            finish(proc)
        state = _program_state(host)
        moving = cell.is_moving()
        q_end = np.degrees(cell.actual_joints())
    assert code == 0, err
    assert len(lines) == 1 and lines[0]["reconnects"] == 0, lines
    assert lines[0]["raised"].startswith(f"the program on the UR controller at {host} was stopped at the "
                                         "controller (pendant or dashboard Stop)")
    assert state == "STOPPED rtde_control" and not moving
    assert HOME_DEG[0] + 1 < q_end[0] < FAR_DEG[0] - 1  # stopped short, and not sent on again


@pytest.mark.parametrize("version, model", [("5.11.0", "UR10"), ("10.7.0", None)], ids=["5.x", "10.x"])
def test_controller_model_from_the_dashboard(tmp_path: Path, version: str, model: str | None) -> None:
    """5.x: the dashboard's `get robot model` (the simulated cell is a UR10); PolyScope X has no dashboard."""
    host = f"{_NET}.{25 + (version != '5.11.0')}"
    with controller(host, tmp_path, version=version, time_scale=0.0):
        proc = python("""
            robot = URRobot(HOST, MotionLimits(np.full(6, -7.0), np.full(6, 7.0), 1.0, 2.0), read_only=True)
            robot.connect()
            t = time.monotonic()
            emit(model=robot.controller_model(), after_s=time.monotonic() - t, reconnects=robot.reconnects)
            robot.close()
        """, host)
        (res,), err, code = finish(proc)
    assert code == 0, err
    assert res["model"] == model and res["after_s"] < 2.0 and res["reconnects"] == 0


def test_a_start_in_protective_stop_names_it_and_fails_fast(tmp_path: Path) -> None:
    """Not 6.6 s and "is the robot powered, brakes released, in remote control?": the protective stop is
    named, with how to clear it, before any control script is uploaded."""
    host = f"{_NET}.27"
    with controller(host, tmp_path, time_scale=0.0) as (ctl, cell):
        ctl.send_signal(signal.SIGUSR1)
        wait_until(lambda: cell.in_protective_stop, 10, "the protective stop")
        t = time.monotonic()
        res = localcal("robot", "move", f"ur://{host}", "--joints", ",".join(map(str, FAR_DEG)))
        took = time.monotonic() - t
        state = _program_state(host)
        moves = cell.move_count
    assert res.returncode == 2 and took < 1.0 + 5, took  # the RTDE setup, plus interpreter start-up
    assert res.stderr.strip().splitlines() == [
        f"localcal: error: the UR robot at {host} is in protective stop: find its cause, clear it on the "
        "pendant (Enable / unlock) or with the dashboard command `unlock protective stop`, then start again"]
    assert state == "STOPPED rtde_control" and moves == 0  # no script was started
