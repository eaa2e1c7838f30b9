"""URRobot without a controller: ur-rtde replaced by recording stand-ins, so we see exactly what is sent."""

from __future__ import annotations

import contextlib
import os
import random
import socket
import sys
import threading
import time
import types
from collections.abc import Iterator

import numpy as np
import pytest

from drivers.base import (
    DriverError,
    MotionLimits,
    MotionRejected,
    ProgramStopped,
    ProtectiveStop,
    Robot,
    SafetyMode,
)
from drivers.guard import JointEnvelope
from drivers.ur import wire
from drivers.ur.errors import (
    ControlInUse,
    ControlNotStarted,
    HandshakeTimeout,
    ScriptNotRunning,
    Unreachable,
)
from drivers.ur.robot import URRobot
from drivers.ur.worker import import_rtde

LIMITS = MotionLimits(np.full(6, -np.pi), np.full(6, np.pi), max_speed_rad_s=0.5, max_accel_rad_s2=1.0)


class FakeArm:
    """Shared state of the stand-in interfaces: moveJ teleports the arm, every call is recorded."""

    def __init__(self) -> None:
        self.q = np.zeros(6)
        self.sent: list[tuple] = []
        self.safety_mode = 1
        self.protective = False
        self.stop_on_move = False
        self.runtime = 2  # RTDE runtime_state: 2 PLAYING, 1 STOPPED
        self.controls = 0  # control interfaces constructed (each one uploads the control script)
        self.control_error: str | None = None  # the control constructor raises this, as ur-rtde's C++ does


def fake_modules(arm: FakeArm) -> tuple[types.ModuleType, types.ModuleType]:
    class Control:
        def __init__(self, host: str, frequency: float = -1.0) -> None:
            if arm.control_error is not None:
                raise RuntimeError(arm.control_error)
            self.host = host
            arm.controls += 1
            arm.runtime = 2  # the constructor uploads and starts the control script

        def isConnected(self) -> bool:  # noqa: N802 - ur-rtde names
            return True

        def isProgramRunning(self) -> bool:  # noqa: N802
            return arm.runtime == 2

        def moveJ(self, q: list, speed: float, accel: float, asynchronous: bool = False) -> bool:  # noqa: N802
            arm.sent.append(("moveJ", tuple(q), speed, accel, asynchronous))
            if arm.stop_on_move:
                arm.protective, arm.safety_mode = True, 3
            if arm.protective:
                return False
            arm.q = np.array(q)
            return True

        def stopJ(self, a: float = 2.0, asynchronous: bool = False) -> None:  # noqa: N802
            arm.sent.append(("stopJ", a))

        def stopScript(self) -> None:  # noqa: N802
            arm.sent.append(("stopScript",))

        def disconnect(self) -> None:
            pass

    class Receive:
        def __init__(self, host: str, frequency: float = -1.0, variables: list | None = None) -> None:
            self.variables = variables

        def isConnected(self) -> bool:  # noqa: N802
            return True

        def getActualQ(self) -> list:  # noqa: N802
            return arm.q.tolist()

        def getActualQd(self) -> list:  # noqa: N802
            return [0.0] * 6

        def getSafetyMode(self) -> int:  # noqa: N802
            return arm.safety_mode

        def getRobotMode(self) -> int:  # noqa: N802
            return 7

        def isProtectiveStopped(self) -> bool:  # noqa: N802
            return arm.protective

        def isEmergencyStopped(self) -> bool:  # noqa: N802
            return False

        def getRuntimeState(self) -> int:  # noqa: N802
            return arm.runtime

        def disconnect(self) -> None:
            pass

    ctrl_mod = types.ModuleType("rtde_control")
    ctrl_mod.RTDEControlInterface = Control
    rcv_mod = types.ModuleType("rtde_receive")
    rcv_mod.RTDEReceiveInterface = Receive
    return ctrl_mod, rcv_mod


@pytest.fixture
def arm(monkeypatch: pytest.MonkeyPatch) -> FakeArm:
    arm = FakeArm()
    ctrl_mod, rcv_mod = fake_modules(arm)
    monkeypatch.setitem(sys.modules, "rtde_control", ctrl_mod)
    monkeypatch.setitem(sys.modules, "rtde_receive", rcv_mod)
    return arm


def connected(envelope: object = None) -> URRobot:
    robot = URRobot("192.0.2.10", LIMITS, envelope=envelope, arrive_tol_rad=1e-9)
    robot.connect()
    return robot


def test_is_a_robot_and_moves_with_async_movej(arm: FakeArm) -> None:
    robot = connected()
    assert isinstance(robot, Robot)
    q = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6])
    np.testing.assert_array_equal(robot.move_joints(q, 0.4, 0.8), q)
    assert arm.sent == [("moveJ", tuple(q), 0.4, 0.8, True)]
    s = robot.status()
    assert s.connected and s.safety is SafetyMode.NORMAL and s.mode == "running" and not s.moving


@pytest.mark.parametrize("q, speed, accel, envelope, message", [
    ([0, 0, 4.0, 0, 0, 0], 0.1, 0.1, None, "joint 3 target 229.183 deg is outside the joint limits"),
    ([0.0] * 5, 0.1, 0.1, None, "has 5 joint values"),
    ([0, 0, 0, np.nan, 0, 0], 0.1, 0.1, None, "joint 4 is not a finite number"),
    ([0.0] * 6, 0.6, 0.1, None, "speed 34.377 deg/s is over the cap"),
    ([0.0] * 6, 0.1, 1.5, None, r"acceleration 85.944 deg/s\^2 is over the cap"),
    ([0.3, 0, 0, 0, 0, 0], 0.1, 0.1, JointEnvelope(np.full(6, -0.2), np.full(6, 0.2)),
     "outside the envelope"),
])
def test_guard_rejects_before_anything_is_sent(arm: FakeArm, q: list, speed: float, accel: float,
                                                envelope: object, message: str) -> None:
    robot = connected(envelope)
    with pytest.raises(MotionRejected, match=message):
        robot.move_joints(np.array(q, dtype=float), speed, accel)
    assert arm.sent == []
    np.testing.assert_array_equal(arm.q, 0.0)


def test_protective_stop_is_reported_and_nothing_is_sent(arm: FakeArm) -> None:
    robot = connected()
    arm.protective, arm.safety_mode = True, 3
    with pytest.raises(ProtectiveStop, match="protective stop before the move"):
        robot.move_joints(np.full(6, 0.1), 0.1, 0.1)
    assert arm.sent == []
    assert robot.status().safety is SafetyMode.PROTECTIVE_STOP and not robot.status().can_move


def test_movej_refused_by_a_stop_raises_protective_stop(arm: FakeArm) -> None:
    """moveJ returning False: the safety state decides the error (here a stop that came as it was sent)."""
    robot = connected()
    arm.stop_on_move = True
    with pytest.raises(ProtectiveStop, match="refused the move"):
        robot.move_joints(np.full(6, 0.1), 0.1, 0.1)
    assert len(arm.sent) == 1
    np.testing.assert_array_equal(arm.q, 0.0)


def test_close_stops_the_control_script(arm: FakeArm) -> None:
    robot = connected()
    robot.close()
    assert arm.sent == [("stopScript",)]
    with pytest.raises(DriverError, match="not connected"):
        robot.read_joints()


def test_missing_extra_is_one_clear_line(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "rtde_control", None)  # import raises ImportError
    with pytest.raises(DriverError) as err:
        import_rtde()
    msg = str(err.value)
    assert "\n" not in msg and "pip install 'localcal[ur]'" in msg and "rtde_control" in msg
    robot = URRobot("192.0.2.10", LIMITS)  # constructing needs nothing; connecting names the extra
    with pytest.raises(DriverError, match=r"localcal\[ur\]"):
        robot.connect()


def test_leaving_the_context_stops_the_arm_first(arm: FakeArm) -> None:
    """Whatever ends the block (here an exception), stopJ goes out before the links are closed."""
    with pytest.raises(RuntimeError, match="campaign bug"):
        with URRobot("192.0.2.10", LIMITS, arrive_tol_rad=1e-9):
            raise RuntimeError("campaign bug")
    assert arm.sent == [("stopJ", 2.0), ("stopScript",)]


def test_a_10x_controller_keeps_its_program_at_close(arm: FakeArm) -> None:
    robot = connected()
    robot.controller_version = (10, 7, 0, 0)  # what the RTDE probe reads from a PolyScope X controller
    robot.close()
    assert arm.sent == [] and "left running (PLAYING)" in robot.controller_state()


def test_stop_on_signals_turns_sigterm_into_a_stop(arm: FakeArm) -> None:
    import os
    import signal

    from drivers.base import StopSignal, stop_on_signals

    robot = connected()
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(StopSignal, match="stopped by SIGTERM") as err:
        with stop_on_signals(robot):
            os.kill(os.getpid(), signal.SIGTERM)
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:  # the handler runs between bytecodes, within this loop
                time.sleep(0.01)
    assert err.value.signum == signal.SIGTERM and isinstance(err.value, KeyboardInterrupt)
    assert arm.sent == [("stopJ", 2.0)]
    assert signal.getsignal(signal.SIGTERM) is before  # restored


def test_the_controller_refusing_a_target_is_motion_rejected(arm: FakeArm, monkeypatch: pytest.MonkeyPatch
                                                             ) -> None:
    """moveJ False with the links up and the script stopped: the controller refused this target."""
    robot = connected()
    refused: list[bool] = []
    monkeypatch.setattr(robot._ctrl, "moveJ", lambda *a: refused.append(True) or False)
    monkeypatch.setattr(robot._ctrl, "isProgramRunning", lambda: not refused)  # the script faults on it
    with pytest.raises(MotionRejected, match=r"refused the move to \[5.730, 0.000.*control script stopped"):
        robot.move_joints(np.array([0.1, 0, 0, 0, 0, 0]), 0.1, 0.1)


def test_a_program_stopped_at_the_controller_is_program_stopped_and_never_restarted(arm: FakeArm) -> None:
    """The links up, no safety stop, the script not running, and localcal did not stop it: an operator stop
    (pendant or dashboard Stop). No reconnect, no new control script, on this call or any later one."""
    robot = connected()
    robot.move_joints(np.full(6, 0.1), 0.1, 0.1)
    arm.runtime = 1  # STOPPED from the pendant
    want = r"stopped at the controller \(pendant or dashboard Stop\), not by localcal.*go on with --resume"
    for _ in range(2):
        with pytest.raises(ProgramStopped, match=want):
            robot.move_joints(np.full(6, 0.2), 0.1, 0.1)
    with pytest.raises(ProgramStopped):
        robot.read_joints()
    assert arm.controls == 1 and robot.reconnects == 0
    assert [c[0] for c in arm.sent] == ["moveJ"]
    robot.close()
    assert [c[0] for c in arm.sent] == ["moveJ"]  # not even stopScript: the program is not localcal's now
    robot.connect()  # an explicit connect (--resume) is the operator's go-ahead: a fresh script
    assert arm.controls == 2
    np.testing.assert_allclose(robot.move_joints(np.full(6, 0.2), 0.1, 0.1), 0.2)


def test_a_pause_shown_before_the_protective_stop_behind_it_is_a_protective_stop(
        arm: FakeArm, monkeypatch: pytest.MonkeyPatch) -> None:
    """The receive link may show the program paused before it shows the safety stop that paused it (a
    transitional package, a client behind on a loaded machine): that is a protective stop, not the
    operator's. Before, the first such package was called an operator stop (a loaded suite run saw it)."""
    robot = connected()
    robot.move_joints(np.full(6, 0.1), 0.1, 0.1)
    arm.runtime = 4  # PAUSED, and for two more packages no safety stop in sight
    reads, state = [], robot._rcv.state

    def late_stop() -> object:
        reads.append(1)
        if len(reads) == 3:
            arm.protective, arm.safety_mode = True, 3
        return state()

    monkeypatch.setattr(robot._rcv, "state", late_stop)
    with pytest.raises(ProtectiveStop, match="protective stop before the move"):
        robot.move_joints(np.full(6, 0.2), 0.1, 0.1)
    assert robot.operator_stop is None and [c[0] for c in arm.sent] == ["moveJ"]


def test_a_script_the_controller_ended_on_a_refused_target_is_uploaded_again(arm: FakeArm,
                                                                           monkeypatch: pytest.MonkeyPatch
                                                                           ) -> None:
    """localcal's own command ended the script: that is no operator stop, the next move re-uploads it."""
    robot = connected()
    ctrl = robot._ctrl

    def refuse(*_: object) -> bool:
        arm.runtime = 1
        return False

    monkeypatch.setattr(ctrl, "moveJ", refuse)
    with pytest.raises(MotionRejected, match="control script stopped on the command"):
        robot.move_joints(np.full(6, 0.1), 0.1, 0.1)
    np.testing.assert_allclose(robot.move_joints(np.full(6, 0.2), 0.1, 0.1), 0.2)
    assert arm.controls == 2 and robot.reconnects == 1


@pytest.mark.parametrize("estop", [False, True], ids=["protective", "emergency"])
def test_a_start_in_a_safety_stop_names_it_at_once(arm: FakeArm, estop: bool,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """No control script is tried on an arm in protective / emergency stop (it would time out and blame
    power, brakes and remote control): the stop is named with how to clear it, before any upload."""
    arm.protective, arm.safety_mode = (not estop), (7 if estop else 3)
    t = time.monotonic()
    with pytest.raises(ProtectiveStop) as err:
        connected()
    msg = str(err.value)
    assert time.monotonic() - t < 1.0 and arm.controls == 0
    if estop:
        assert "is in emergency stop: release the e-stop button" in msg
    else:
        assert "is in protective stop" in msg and "`unlock protective stop`" in msg
    assert "brakes" not in msg or estop


@contextlib.contextmanager
def stub_dashboard(answer: str | None) -> Iterator[tuple[str, list[str]]]:
    """A dashboard server on a loopback address of its own: the welcome line, then `answer` to every
    command (None: it never answers). Yields (host, the commands it got)."""
    host = f"127.{10 + os.getpid() % 240}.9.{random.randint(2, 254)}"
    srv = socket.create_server((host, 29999))
    got: list[str] = []

    def serve() -> None:
        while True:
            try:
                conn, _ = srv.accept()
            except OSError:
                return
            with conn:
                conn.sendall(b"Connected: Universal Robots Dashboard Server\n")
                for raw in conn.makefile("rb"):
                    got.append(raw.decode().strip())
                    if answer is None:
                        conn.recv(1)  # hold the line open, say nothing, until the client gives up
                        break
                    conn.sendall(answer.encode() + b"\n")

    threading.Thread(target=serve, daemon=True).start()
    try:
        yield host, got
    finally:
        srv.close()


@pytest.mark.parametrize("answer, model", [("UR10", "UR10"), ("UR5", "UR5"),
                                           ("could not understand: 'get robot model'", None)])
def test_controller_model_is_the_dashboards_answer(answer: str, model: str | None) -> None:
    with stub_dashboard(answer) as (host, got):
        robot = URRobot(host, LIMITS)
        assert robot.controller_model() == model
        assert robot.controller_model() == model  # asked once, kept
    assert got == ["get robot model"]


def test_controller_model_is_none_without_a_dashboard_and_never_hangs() -> None:
    robot = URRobot("127.0.0.1", LIMITS)
    robot.controller_version = (10, 7, 0, 0)  # PolyScope X: no dashboard server, not even asked
    assert robot.controller_model() is None
    with stub_dashboard(None) as (host, got):  # a dashboard that never answers: None within its bound
        t = time.monotonic()
        assert URRobot(host, LIMITS).controller_model() is None
        assert time.monotonic() - t < 2.0 + 1.0 and got == ["get robot model"]
    free = f"127.{10 + os.getpid() % 240}.8.1"  # nothing listens there: refused at once
    assert URRobot(free, LIMITS).controller_model() is None


# ---- typed faults: raised where the condition is known, each still a drivers.base error ----------------
@pytest.mark.parametrize("cxx, kind, message", [
    ("One of the RTDE input registers are already in use! Currently you must disable the EtherNet/IP adapter",
     ControlInUse, "another client already controls the UR controller at 192.0.2.10 (its RTDE input "
                   "registers are in use): one control client at a time; end the other one first"),
    ("RTDE control script is not running!", ControlNotStarted,
     "cannot start control of the UR controller at 192.0.2.10: RTDE control script is not running! (is the "
     "robot powered, brakes released, in remote control?)"),
])
def test_a_control_interface_that_does_not_start_is_typed(arm: FakeArm, cxx: str, kind: type,
                                                          message: str) -> None:
    arm.control_error = cxx
    with pytest.raises(kind) as err:
        connected()
    assert isinstance(err.value, DriverError) and str(err.value) == message


def test_a_move_the_running_script_does_not_run_is_script_not_running(arm: FakeArm,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    robot = connected()
    monkeypatch.setattr(robot._ctrl, "moveJ", lambda *a: False)  # refused, the script still running
    with pytest.raises(ScriptNotRunning, match="did not run the move \\(control script not running\\)"):
        robot.move_joints(np.full(6, 0.1), 0.1, 0.1)
    assert robot.reconnects == 0


def test_the_rtde_probe_tells_a_silent_listener_from_nothing_there() -> None:
    host = f"127.{10 + os.getpid() % 240}.8.{random.randint(2, 254)}"
    with socket.create_server((host, wire.RTDE_PORT)) as srv:  # accepts (backlog), never answers
        t = time.monotonic()
        with pytest.raises(HandshakeTimeout, match="did not answer the RTDE handshake within 0.3 s"):
            wire.probe_rtde(host, 0.3)
        assert time.monotonic() - t < 0.3 + 1.0
        srv.close()
    with pytest.raises(Unreachable, match=f"cannot connect to the UR controller at {host} .*refused"):
        wire.probe_rtde(host, 0.3)

