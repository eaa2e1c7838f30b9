"""A loopback fake Universal Robots controller that the unmodified ur-rtde client talks to.

Run it in its own process (the ur-rtde constructors hold the GIL, so a fake in a thread of the client's
process deadlocks):

    localcal sim ur --host 127.0.0.21 [--cell CONFIG.toml] [--state FILE] [--version 5.11.0] [--verbose]

It binds only to 127.0.0.0/8 and serves, on the fixed UR ports of that address:
  * RTDE on 30004 (V v O I S P U): U output packages streamed at the requested frequency (<= 500 Hz) with
    actual_q, actual_qd (the exact derivative of the Cell's trapezoidal profile, not a finite difference),
    actual_qdd etc. read from the simulated Cell at one instant, the package's timestamp; input registers
    kept for the emulated control script.
  * dashboard on 29999 (only for reported major < 10): welcome line, PolyscopeVersion, get serial number,
    get robot model (the cell's UR family name, e.g. UR10), is in remote control, stop, programState,
    robotmode, safetystatus, running, unlock protective stop, quit... `stop` ends the program as on a 5.x
    controller: the arm brakes along its path at its move's acceleration and comes to rest, runtime_state
    is STOPPED, and only a new upload of the script starts a program again.
  * script upload on 30003 (3.x, 5.x, 10.10+): the `def rtde_control():` program is accepted, runtime_state
    goes to PLAYING and the control script's register protocol is emulated: moveJ (command 1, sync or
    async) drives cell.command_joints and signals done once the simulated arm has arrived; stopJ (34)
    halts the arm at once; stopScript (255) ends the program (the arm brakes to rest). Every other command
    (moveL, servoJ, speedJ and the other real-time ones, the getters) is not emulated: the program stops
    with a log warning, as a real controller's does on a script fault, so the client gets False or a
    stopped program, never a success without effect. Other programs are logged and ignored.
  * reported 10.0-10.9: RTDE only, the control script already PLAYING.

Simulation control, across processes (POSIX signals to the controller's pid):
  * SIGUSR1: protective stop (cell.trigger_protective_stop; the arm halts, the program pauses);
    cleared with the dashboard command `unlock protective stop` (the paused program is then stopped, as the
    operator would have to press play again; ur-rtde re-uploads it on reconnect / reuploadScript).
  * SIGUSR2: drop every client connection now (listeners stay open, the control script keeps running, an
    async move it runs goes on), the way a pulled network cable looks to the client. As on a real
    controller, the arm brakes to rest when the program ends or is replaced (stopScript, dashboard stop,
    the client re-uploading its script after reconnecting).
  * SIGTERM / SIGINT: close everything and exit 0.
With --state FILE the Cell's dynamic state lives in that shared file, so a tracker emulator built from the
same config measures the arm this controller moves (and sees a protective stop set by either side).
One line `ur_controller: ready ...` is printed on stdout once all ports listen.
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import os
import re
import select
import signal
import socket
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from calib import se3
from calib.errors import InputError
from calib.motion import trapezoid_time_s
from drivers.base import MotionRejected, ProtectiveStop
from drivers.sim.cell import Cell, CellConfig
from drivers.ur.wire import UR_MAX_ACCEL_RAD_S2, UR_MAX_SPEED_RAD_S, recv_exact

log = logging.getLogger("ur_controller")

RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT = 30004, 29999, 30003
LOOPBACK = ipaddress.ip_network("127.0.0.0/8")
MAX_FREQUENCY_HZ = 500.0
SNAPSHOT_S = 0.0019  # streams at 500 Hz share one reading of the arm per period

# runtime_state values (RTDE guide)
STOPPED, PLAYING, PAUSED = 1, 2, 4
# safety_mode / robot_mode values (RTDE guide)
SAFETY_NORMAL, SAFETY_PROTECTIVE = 1, 3
ROBOT_RUNNING = 7
# output_int_register_0 of the control script
READY, DONE = 1, 2
# commands of the control script we act on; every other one stops the program (not emulated)
CMD_NONE, CMD_MOVEJ, CMD_STOPJ, CMD_STOP_SCRIPT = 0, 1, 34, 255
# the real-time ones (force mode 6, speedJ 9, speedL 10, servoJ 11, servoL 24, ...): the real script runs
# them while it signals ready, and ur-rtde returns True as soon as one is sent, without waiting for done
REALTIME_CMDS = frozenset({6, 9, 10, 11, 24, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71})
SERIAL_NUMBER = "20185500001"

_VEC6 = frozenset(
    "target_q target_qd target_qdd target_current target_moment actual_q actual_qd actual_qdd actual_current "
    "actual_current_as_torque actual_moment joint_control_output actual_TCP_pose actual_TCP_speed "
    "actual_TCP_force target_TCP_pose target_TCP_speed joint_temperatures actual_joint_voltage ft_raw_wrench "
    "payload_inertia".split()
)
_VEC3 = frozenset("actual_tool_accelerometer payload_cog elbow_position elbow_velocity".split())
_INT32 = frozenset({"robot_mode", "safety_mode"})
_UINT32 = frozenset(
    "runtime_state robot_status_bits safety_status_bits output_bit_registers0_to_31 "
    "output_bit_registers32_to_63".split()
)
_UINT64 = frozenset({"actual_digital_input_bits", "actual_digital_output_bits"})
_DOUBLE = frozenset(
    "timestamp actual_execution_time speed_scaling target_speed_fraction actual_momentum actual_main_voltage "
    "actual_robot_voltage actual_robot_current standard_analog_input0 standard_analog_input1 "
    "standard_analog_output0 standard_analog_output1 payload".split()
)
_INPUT_UINT8 = frozenset(
    "standard_digital_output_mask standard_digital_output configurable_digital_output_mask "
    "configurable_digital_output tool_digital_output_mask tool_digital_output standard_analog_output_mask "
    "standard_analog_output_type".split()
)
_REG = re.compile(r"^(input|output)_(int|double|bit)_register_(\d+)$")
_PACK = {"VECTOR6D": "6d", "VECTOR3D": "3d", "VECTOR6INT32": "6i", "INT32": "i", "UINT32": "I", "UINT64": "Q",
         "DOUBLE": "d", "UINT8": "B", "BOOL": "?"}


def output_type(name: str) -> str | None:
    """The RTDE type the ur-rtde client unpacks for an output name, None when we do not provide it."""
    m = _REG.match(name)
    if m:
        if int(m.group(3)) > 47:
            return None
        return {"int": "INT32", "double": "DOUBLE", "bit": "BOOL"}[m.group(2)]
    for names, kind in ((_VEC6, "VECTOR6D"), (_VEC3, "VECTOR3D"), (_INT32, "INT32"), (_UINT32, "UINT32"),
                        (_UINT64, "UINT64"), (_DOUBLE, "DOUBLE")):
        if name in names:
            return kind
    return "VECTOR6INT32" if name == "joint_mode" else None


def input_type(name: str) -> str | None:
    """The RTDE type of an input field, None for names this controller does not know."""
    m = _REG.match(name)
    if m and m.group(1) == "input" and int(m.group(3)) <= 47:
        return {"int": "INT32", "double": "DOUBLE", "bit": "BOOL"}[m.group(2)]
    if name in _INPUT_UINT8:
        return "UINT8"
    if name == "speed_slider_mask":
        return "UINT32"
    if name in ("speed_slider_fraction", "standard_analog_output_0", "standard_analog_output_1"):
        return "DOUBLE"
    return "VECTOR6D" if name == "external_force_torque" else None


_ONLY_LOOPBACK = "the simulated UR controller binds to 127.0.0.0/8 only"


def check_loopback(host: str) -> str:
    """The host as an IPv4 literal inside 127.0.0.0/8; anything else is refused (this is a simulator)."""
    if host == "localhost":
        host = "127.0.0.1"
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        raise InputError(f"--host {host}: {_ONLY_LOOPBACK} ('{host}' is not an IP address)") from None
    if addr not in LOOPBACK:
        raise InputError(f"--host {host}: {_ONLY_LOOPBACK} ({host} is not a loopback address)")
    return str(addr)


def parse_version(text: str) -> tuple[int, int, int, int]:
    """'5.11.0' or '5.11.0.108249' → (major, minor, bugfix, build)."""
    parts = text.strip().split(".")
    try:
        nums = [int(p) for p in parts]
    except ValueError:
        nums = []
    if not 2 <= len(nums) <= 4 or nums[0] not in (3, 5, 10):
        raise InputError(f"--version '{text}' is not a UR software version like 5.11.0 or 10.7.0 "
                         "(major 3, 5 or 10)")
    nums += [0] * (4 - len(nums))
    if nums[3] == 0:
        nums[3] = 108249
    return nums[0], nums[1], nums[2], nums[3]


def sim_move_time_s(d: float, v: float, a: float) -> float:
    """How long this controller takes (at time scale 1) for a joint move of d rad at v rad/s, a rad/s^2:
    the Cell's trapezoid (triangle when d < v^2 / a), which peaks at exactly v and a."""
    if d <= 0:
        return 0.0
    return float(trapezoid_time_s(d, v, a))


_UR_FAMILY = re.compile(r"(?:^|[^a-z0-9])ur(\d{1,2})e?(?:$|[^a-z0-9])", re.IGNORECASE)


def ur_robot_model(model_name: str) -> str | None:
    """The dashboard's `get robot model` answer for a cell model name: 'ur10' -> 'UR10', 'ur5e' -> 'UR5'.

    The real dashboard server answers the family name, UR3 / UR5 / UR10 / UR16 / UR20 / UR30, with no
    'e' for an e-Series arm (clients tell e-Series from CB3 by the software version, 5.x vs 3.x), so a
    UR10e cell answers UR10 as its controller would. None for a model that is not a UR arm."""
    m = _UR_FAMILY.search(model_name)
    return f"UR{m.group(1)}" if m else None


class _Snapshot:
    """One consistent reading of the simulated arm, shared by all streams for about a millisecond."""

    __slots__ = ("t", "q", "qd", "qdd", "target_q", "protective", "moving")

    def __init__(self, t: float, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, target_q: np.ndarray,
                 protective: bool, moving: bool) -> None:
        self.t, self.q, self.qd, self.qdd, self.target_q = t, q, qd, qdd, target_q
        self.protective, self.moving = protective, moving


class _Session(Protocol):
    def run(self) -> None: ...


# a port's session class: one is built per accepted client, its run() serves the client until it leaves
SessionFactory = Callable[["FakeURController", socket.socket], _Session]


class FakeURController:
    """Serves RTDE / dashboard / script ports for one Cell on one loopback address (threads inside)."""

    def __init__(self, host: str, cell: Any, version: str = "5.11.0") -> None:
        self.host = check_loopback(host)
        self.version = parse_version(version)
        if cell.n_joints != 6:
            raise InputError(f"a UR controller drives 6 joints; the cell's robot model has {cell.n_joints}")
        model = ur_robot_model(cell.model.name)
        if model is None:
            raise InputError(f"the simulated UR controller needs a UR arm; the cell's robot model "
                             f"'{cell.model.name}' is not one (ur3, ur5, ur10, ur16, ur20, ur30, or e)")
        self.robot_model = model
        self.cell = cell
        self._max_speed, self._max_accel = UR_MAX_SPEED_RAD_S, UR_MAX_ACCEL_RAD_S2
        self._move_accel = UR_MAX_ACCEL_RAD_S2  # the last move's: a program stop brakes at it
        major, minor = self.version[:2]
        self.has_dashboard = major < 10
        self.has_script_port = major in (3, 5) or (major == 10 and minor >= 10)
        self._lock = threading.RLock()
        self._t0 = time.monotonic()
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.runtime_state = STOPPED
        self._script: _ControlScript | None = None
        self._snap: _Snapshot | None = None
        self._listeners: list[socket.socket] = []
        self._clients: set[socket.socket] = set()
        self._stopped = threading.Event()
        self.need_tcp = False
        self.input_owner: dict[str, object] = {}  # RTDE input name -> the session that set it up
        self.inputs_changed = threading.Event()  # wakes the control script when a command arrives
        if not self.has_script_port:  # 10.0-10.9: the control program was started on the pendant
            self.start_script(offset=0)
            self._wait_playing()

    # ---- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        ports: list[tuple[int, SessionFactory]] = [(RTDE_PORT, _RtdeSession)]
        if self.has_dashboard:
            ports.append((DASHBOARD_PORT, _DashboardSession))
        if self.has_script_port:
            ports.append((SCRIPT_PORT, _ScriptSession))
        for port, session in ports:
            srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                srv.bind((self.host, port))
            except OSError as exc:
                self.stop()
                raise OSError(f"cannot listen on {self.host}:{port}: {exc.strerror}") from None
            srv.listen(8)
            self._listeners.append(srv)
            threading.Thread(target=self._accept, args=(srv, session), daemon=True,
                             name=f"accept{port}").start()

    def stop(self) -> None:
        self._stopped.set()
        if self._script:
            self._script.terminate()
        for srv in self._listeners:
            srv.close()
        self.drop_connections()

    @property
    def stopped(self) -> bool:
        return self._stopped.is_set()

    def _accept(self, srv: socket.socket, session: SessionFactory) -> None:
        while not self._stopped.is_set():
            try:
                conn, _ = srv.accept()
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._clients.add(conn)
            threading.Thread(target=self._serve_client, args=(session, conn), daemon=True).start()

    def _serve_client(self, session: SessionFactory, conn: socket.socket) -> None:
        try:
            session(self, conn).run()
        except (OSError, ConnectionError, struct.error):
            pass
        finally:
            with self._lock:
                self._clients.discard(conn)
            conn.close()

    # ---- simulation control ----------------------------------------------------------------------
    def drop_connections(self) -> None:
        """Close every client socket at once (SIGUSR2): what a pulled cable looks like to the client."""
        with self._lock:
            clients, self._clients = list(self._clients), set()
        for c in clients:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            c.close()
        log.info("dropped %d connections", len(clients))

    def protective_stop(self) -> None:
        """SIGUSR1: the cell goes into protective stop; the arm halts where it is."""
        self.cell.trigger_protective_stop()
        self.inputs_changed.set()
        log.info("protective stop")

    def unlock_protective_stop(self) -> None:
        self.cell.clear_protective_stop()
        log.info("protective stop cleared")

    def halt(self, decel: float | None = None) -> float:
        """Stop the arm: where it is now (protective stop, stopJ), or braking along its path at decel rad/s^2
        (capped at a UR joint's) as a program stop does; the seconds until it is at rest."""
        try:
            if decel is None:
                self.cell.halt()
                return 0.0
            return float(self.cell.halt(min(decel, self._max_accel)))
        except Exception as exc:  # noqa: BLE001 - a cell refusing to halt must not kill the server
            log.warning("halt failed: %s", exc)
            return 0.0

    def brake_to_rest(self) -> None:
        """A program ends (dashboard stop, stopScript, a new upload): the arm brakes at its move's
        acceleration and comes to rest (a 5.x controller's stop of a running program)."""
        if self.cell.is_moving():
            self.halt(self._move_accel)

    # ---- control script ------------------------------------------------------------------------
    def start_script(self, offset: int) -> None:
        with self._lock:
            if self._script:
                self._script.terminate()
            self._script = _ControlScript(self, offset)
        self._script.start()

    def _wait_playing(self, timeout_s: float = 2.0) -> None:
        """Block until the control script runs, so the ready line is never ahead of the program."""
        deadline = time.monotonic() + timeout_s
        while self.runtime_state != PLAYING and time.monotonic() < deadline:
            time.sleep(0.001)

    def claim_inputs(self, session: object, names: list[str]) -> list[bool]:
        """Per name: True when `session` may write it (a real controller gives an input to one client)."""
        with self._lock:
            free = [self.input_owner.get(n, session) is session for n in names]
            if all(free):
                for n in names:
                    self.input_owner[n] = session
            return free

    def release_inputs(self, session: object) -> None:
        with self._lock:
            for n in [n for n, owner in self.input_owner.items() if owner is session]:
                del self.input_owner[n]

    def set_runtime_state(self, state: int) -> None:
        with self._lock:
            self.runtime_state = state

    def command_joints(self, q: np.ndarray, speed: float, accel: float) -> float:
        """Start a move whose peak joint speed and acceleration stay within the commanded ones (and within
        what a UR joint may do, whatever it got); returns its duration."""
        v, a = min(speed, self._max_speed), min(accel, self._max_accel)
        duration = self.cell.command_joints(q, v, a)  # refuses v, a <= 0 in one line
        self._move_accel = a
        return duration

    # ---- state for the RTDE stream -----------------------------------------------------------------
    def snapshot(self) -> _Snapshot:
        """The arm at one instant: q, qd, qdd from the Cell's profile at the time the timestamp says."""
        now = time.monotonic()
        with self._lock:
            snap = self._snap
            if snap is not None and now - snap.t - self._t0 < SNAPSHOT_S:
                return snap
            t, q, qd, qdd, protective = self.cell.motion_and_stop()
            target = np.asarray(self.cell.target_joints(), float)
            self._snap = _Snapshot(t - self._t0, q, qd, qdd, target, protective, bool(np.any(qd != 0.0)))
            return self._snap

    def tcp_pose(self, q: np.ndarray) -> list[float]:
        """Nominal flange pose [x, y, z (m), rotation vector (rad)], as actual_TCP_pose with no TCP."""
        T = self.cell.model.fk(q)
        return [*(T[:3, 3] / 1000.0), *se3.rotvec_of(T[:3, :3])]

    def output_getter(self, name: str) -> Callable[[_Snapshot], Any]:
        """A function snap -> value for one output name, resolved once per recipe (not per package)."""
        m = _REG.match(name)
        if m or name not in _GETTERS:
            return lambda snap: self.output_value(name, snap)
        getter = _GETTERS[name]
        return lambda snap: getter(self, snap)

    def output_value(self, name: str, snap: _Snapshot) -> Any:
        m = _REG.match(name)
        if m:
            io, kind, i = m.group(1), m.group(2), int(m.group(3))
            registers: dict[tuple[str, str], list[int] | list[float]] = {
                ("output", "int"): self.out_int, ("output", "double"): self.out_double,
                ("input", "int"): self.in_int, ("input", "double"): self.in_double}
            regs = registers.get((io, kind))
            return regs[i] if regs is not None else False
        getter = _GETTERS.get(name)
        if getter is not None:
            return getter(self, snap)
        kind = output_type(name)
        return [0.0] * 6 if kind == "VECTOR6D" else [0.0] * 3 if kind == "VECTOR3D" else [0] * 6 if kind == \
            "VECTOR6INT32" else 0.0 if kind == "DOUBLE" else 0


def _safety_bits(c: FakeURController, s: _Snapshot) -> int:
    return (1 << 2) | (1 << 10) if s.protective else 1  # bit 2 protective stop, bit 0 normal mode


_GETTERS: dict[str, Callable[[FakeURController, _Snapshot], Any]] = {
    "timestamp": lambda c, s: s.t,
    "actual_q": lambda c, s: list(s.q),
    "actual_qd": lambda c, s: list(s.qd),
    "actual_qdd": lambda c, s: list(s.qdd),
    "target_q": lambda c, s: list(s.target_q),
    "target_qd": lambda c, s: list(s.qd),  # the simulated arm follows its profile exactly
    "target_qdd": lambda c, s: list(s.qdd),
    "actual_TCP_pose": lambda c, s: c.tcp_pose(s.q),
    "target_TCP_pose": lambda c, s: c.tcp_pose(s.target_q),
    "robot_mode": lambda c, s: ROBOT_RUNNING,
    "joint_mode": lambda c, s: [253] * 6,  # JOINT_RUNNING
    "safety_mode": lambda c, s: SAFETY_PROTECTIVE if s.protective else SAFETY_NORMAL,
    "safety_status_bits": _safety_bits,
    "runtime_state": lambda c, s: c.runtime_state,
    "robot_status_bits": lambda c, s: 0b1 | (0b10 if c.runtime_state == PLAYING else 0),
    "speed_scaling": lambda c, s: 1.0,
    "target_speed_fraction": lambda c, s: 1.0,
    "actual_main_voltage": lambda c, s: 48.0,
    "actual_robot_voltage": lambda c, s: 48.0,
    "actual_joint_voltage": lambda c, s: [48.0] * 6,
    "joint_temperatures": lambda c, s: [30.0] * 6,
    "actual_execution_time": lambda c, s: 0.1,
}


class _ControlScript(threading.Thread):
    """The rtde_control program's register protocol, run against the Cell (one tick every 2 ms)."""

    def __init__(self, ctl: FakeURController, offset: int) -> None:
        super().__init__(daemon=True, name="control-script")
        self.ctl, self.off = ctl, offset
        self._quit = threading.Event()
        self._wr_count = 0
        self._op_id = 0
        self._async_running = False

    def terminate(self) -> None:
        """End the program (stopped from the dashboard or replaced by an upload): its motion stops too."""
        self._quit.set()
        self.ctl.inputs_changed.set()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(timeout=2.0)
        self._halt_motion()

    def _halt_motion(self) -> None:
        self.ctl.brake_to_rest()  # a real controller brings the arm to rest when a program ends

    # registers, with the upper-range offset the client injected into the script
    def _in_int(self, i: int) -> int:
        return self.ctl.in_int[i + self.off]

    def _in_double(self, i: int) -> float:
        return self.ctl.in_double[i + self.off]

    def _out_int(self, i: int, value: int) -> None:
        self.ctl.out_int[i + self.off] = int(value)

    def _async_progress(self, value: int) -> None:
        """output_int_register_2: write count bits 16-23, op id 24-30, running bit 15, progress 0-14."""
        self._wr_count = (self._wr_count + 1) % 128
        if value == 0:
            self._op_id = (self._op_id + 1) % 128
        reg = (self._wr_count << 16) | (self._op_id << 24)
        if value >= 0:
            reg |= 0x8000 | min(value, 0x7FFF)
        self._out_int(2, reg)

    def run(self) -> None:
        ctl = self.ctl
        time.sleep(0.02)  # the program takes a moment to start
        self._async_progress(-1)
        self._out_int(0, READY)
        ctl.set_runtime_state(PLAYING)
        executing = False
        while True:
            # idle, the program waits for a command (woken by the RTDE input that carries it) and looks at
            # the safety state every 20 ms; busy, it ticks every 2 ms like the real script's loop
            if ctl.inputs_changed.wait(0.002 if executing or self._async_running else 0.02):
                ctl.inputs_changed.clear()
            if self._quit.is_set():
                break
            if ctl.cell.in_protective_stop:
                self._paused()
                return
            if self._async_running and not ctl.cell.is_moving():
                self._async_running = False
                self._async_progress(-1)
            cmd = self._in_int(0)
            if cmd == CMD_NONE:
                executing = False
                self._out_int(0, READY)
            elif not executing:
                executing = True
                if not self._process(cmd):
                    return
        if ctl._script is self:
            ctl.set_runtime_state(STOPPED)

    def _paused(self) -> None:
        """Protective stop: the program pauses until the stop is cleared, then it is stopped."""
        self.ctl.halt()
        self._async_running = False
        self.ctl.set_runtime_state(PAUSED)
        while self.ctl.cell.in_protective_stop and not self._quit.wait(0.005):
            pass
        if self.ctl._script is self:
            self.ctl.set_runtime_state(STOPPED)

    def _process(self, cmd: int) -> bool:
        """Run one command; False when the program ends (stopScript, runtime error, protective stop)."""
        if cmd == CMD_STOP_SCRIPT:
            log.info("stopScript")
            self._halt_motion()
            self.ctl.set_runtime_state(STOPPED)
            return False
        if cmd == CMD_MOVEJ:
            return self._movej()
        if cmd == CMD_STOPJ:
            # halted at once, where a real stopj(a) brakes at a: a client's stop (URRobot.stop, its
            # deadline and signal paths) relies on the arm being at rest when it returns, even on a cell
            # slowed down by time_scale
            self.ctl.halt()
            self._async_running = False
            self._async_progress(-1)
            self._out_int(0, DONE)
            return True
        # e.g. moveL, servoJ, speedJ: acknowledging them without moving would be a false success
        kind = "real-time " if cmd in REALTIME_CMDS else ""
        log.warning("%scontrol-script command %d is not emulated: program stopped", kind, cmd)
        self._halt_motion()
        self.ctl.set_runtime_state(STOPPED)
        return False

    def _movej(self) -> bool:
        q = np.array([self._in_double(i) for i in range(6)])
        speed, accel, asynchronous = self._in_double(6), self._in_double(7), self._in_int(1) == 1
        try:
            self.ctl.command_joints(q, speed, accel)
        except ProtectiveStop:
            self._paused()
            return False
        except MotionRejected as exc:  # the real script faults on an unreachable target: program stops
            log.warning("movej refused, program stopped: %s", exc)
            self.ctl.set_runtime_state(STOPPED)
            return False
        if asynchronous:
            self._async_running = True
            self._async_progress(0)
        else:
            while self.ctl.cell.is_moving():
                if self.ctl.cell.in_protective_stop:
                    self._paused()
                    return False
                if self._quit.wait(0.002):
                    return False
            if self.ctl.cell.in_protective_stop:  # a move the cell stopped short
                self._paused()
                return False
        self._out_int(0, DONE)
        return True


class _RtdeSession:
    """One RTDE client: request/reply setup, then a streaming thread for U packages."""

    def __init__(self, ctl: FakeURController, sock: socket.socket) -> None:
        self.ctl, self.sock = ctl, sock
        self._wlock = threading.Lock()
        self._outputs: list[str] = []
        self._out_fmt = ""
        self._frequency = 125.0
        self._inputs: dict[int, list[tuple[str, str]]] = {}
        self._streaming = threading.Event()
        self._closed = threading.Event()

    def send(self, kind: str, payload: bytes = b"") -> None:
        with self._wlock:
            self.sock.sendall(struct.pack(">HB", 3 + len(payload), ord(kind)) + payload)

    def run(self) -> None:
        try:
            while True:
                size, kind = struct.unpack(">HB", recv_exact(self.sock, 3))
                payload = recv_exact(self.sock, size - 3) if size > 3 else b""
                self._handle(chr(kind), payload)
        finally:
            self._closed.set()
            self.ctl.release_inputs(self)

    def _handle(self, kind: str, payload: bytes) -> None:
        ctl = self.ctl
        if kind == "V":
            (proto,) = struct.unpack(">H", payload[:2])
            self.send("V", struct.pack(">B", 1 if proto in (1, 2) else 0))
        elif kind == "v":
            self.send("v", struct.pack(">IIII", *ctl.version))
        elif kind == "O":
            (freq,) = struct.unpack(">d", payload[:8])
            names = [n for n in payload[8:].decode().split(",") if n]
            types = [output_type(n) or "NOT_FOUND" for n in names]
            if "NOT_FOUND" not in types:
                self._outputs = names
                self._out_fmt = ">B" + "".join(_PACK[t] for t in types)
                self._frequency = min(max(freq, 1.0), MAX_FREQUENCY_HZ)
                ctl.need_tcp = ctl.need_tcp or any("TCP_pose" in n for n in names)
            self.send("O", struct.pack(">B", 1) + ",".join(types).encode())
        elif kind == "I":
            names = [n for n in payload.decode().split(",") if n]
            types = [input_type(n) or "NOT_FOUND" for n in names]
            rid = len(self._inputs) + 1
            if "NOT_FOUND" not in types:
                free = ctl.claim_inputs(self, names)
                types = [t if ok else "IN_USE" for t, ok in zip(types, free, strict=True)]
            if "NOT_FOUND" not in types and "IN_USE" not in types:
                self._inputs[rid] = list(zip(names, types, strict=True))
            elif "IN_USE" in types:
                log.info("RTDE inputs refused: in use by another client")
            self.send("I", struct.pack(">B", rid) + ",".join(types).encode())
        elif kind == "S":
            self.send("S", b"\x01")
            if not self._streaming.is_set():
                self._streaming.set()
                threading.Thread(target=self._stream, daemon=True, name="rtde-stream").start()
        elif kind == "P":
            self._streaming.clear()
            self.send("P", b"\x01")
        elif kind == "U":
            self._apply_inputs(payload)
        else:
            log.info("RTDE message type %r ignored", kind)

    def _apply_inputs(self, payload: bytes) -> None:
        recipe = self._inputs.get(payload[0])
        if recipe is None:
            return
        pos, data = 1, payload
        ctl = self.ctl
        with ctl._lock:
            for name, kind in recipe:
                fmt = ">" + _PACK[kind]
                n = struct.calcsize(fmt)
                if pos + n > len(data):
                    break  # lenient with short packages: apply what is there
                value = struct.unpack_from(fmt, data, pos)
                pos += n
                m = _REG.match(name)
                if m and m.group(2) == "int":
                    ctl.in_int[int(m.group(3))] = value[0]
                elif m and m.group(2) == "double":
                    ctl.in_double[int(m.group(3))] = value[0]
        ctl.inputs_changed.set()

    def _stream(self) -> None:
        period = 1.0 / self._frequency
        getters = [self.ctl.output_getter(n) for n in self._outputs]
        pack = struct.Struct(self._out_fmt).pack
        next_t = time.monotonic()
        while self._streaming.is_set() and not self._closed.is_set():
            snap = self.ctl.snapshot()
            values: list[Any] = [1]
            for get in getters:
                v = get(snap)
                if isinstance(v, list):
                    values.extend(v)
                else:
                    values.append(v)
            try:
                self.send("U", pack(*values))
            except OSError:
                return
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.monotonic()  # fell behind: do not burst to catch up


class _DashboardSession:
    """Dashboard server: one line in, one line out."""

    def __init__(self, ctl: FakeURController, sock: socket.socket) -> None:
        self.ctl, self.sock = ctl, sock

    def run(self) -> None:
        self.sock.sendall(b"Connected: Universal Robots Dashboard Server\n")
        f = self.sock.makefile("rb")
        for raw in f:
            cmd = raw.decode(errors="replace").strip()
            reply = self.reply(cmd)
            self.sock.sendall(reply.encode() + b"\n")
            if cmd == "quit":
                return

    def reply(self, cmd: str) -> str:
        ctl = self.ctl
        major, minor, bugfix, build = ctl.version
        low = cmd.lower()
        state = {PLAYING: "PLAYING", PAUSED: "PAUSED"}.get(ctl.runtime_state, "STOPPED")
        protective = bool(ctl.cell.in_protective_stop)
        table = {
            "polyscopeversion": f"URSoftware {major}.{minor}.{bugfix}.{build} (Jan 01 2024)",
            "get serial number": SERIAL_NUMBER,
            "get robot model": ctl.robot_model,
            "is in remote control": "true",
            "stop": "Stopped",
            "pause": "Pausing program",
            "programstate": f"{state} rtde_control",
            "running": f"Program running: {'true' if ctl.runtime_state == PLAYING else 'false'}",
            "robotmode": "Robotmode: RUNNING",
            "safetystatus": f"Safetystatus: {'PROTECTIVE_STOP' if protective else 'NORMAL'}",
            "safetymode": f"Safetymode: {'PROTECTIVE_STOP' if protective else 'NORMAL'}",
            "power on": "Powering on",
            "brake release": "Brake releasing",
            "close popup": "closing popup",
            "close safety popup": "closing safety popup",
            "quit": "Disconnected",
        }
        if low in ("stop", "pause", "unlock protective stop"):
            log.info("dashboard %s", low)
        if low == "stop" and ctl._script:
            ctl._script.terminate()
            ctl.set_runtime_state(STOPPED)
        if low == "unlock protective stop":
            ctl.unlock_protective_stop()
            return "Protective stop releasing"
        return table.get(low, f"could not understand: '{cmd}'")


class _ScriptSession:
    """Port 30003: collects an uploaded program; `def rtde_control():` starts the emulated control script."""

    def __init__(self, ctl: FakeURController, sock: socket.socket) -> None:
        self.ctl, self.sock = ctl, sock

    def run(self) -> None:
        buf = b""
        while True:
            try:
                chunk = self.sock.recv(65536)
            except TimeoutError:
                chunk = None
            if chunk == b"":  # the client closed: a program it sent whole still runs, as on a controller
                if buf.rstrip().endswith(b"\nend"):
                    log.info("program received whole as the connection closed")
                    self._program(buf.decode(errors="replace"))
                elif buf.strip():
                    log.info("incomplete program (%d bytes) ignored: the connection closed", len(buf))
                return
            if chunk:
                buf += chunk
                if buf.rstrip().endswith(b"\nend"):
                    self.sock.settimeout(0.05)  # complete unless more arrives right away
                continue
            self.sock.settimeout(None)
            self._program(buf.decode(errors="replace"))
            buf = b""

    def _program(self, text: str) -> None:
        first = text.lstrip().split("\n", 1)[0].strip()
        if first != "def rtde_control():":
            log.info("program %r ignored (only rtde_control is emulated)", first[:60])
            return
        m = re.search(r"reg_offset_int = # int register offset\n?\s*(\d+)", text)
        offset = int(m.group(1)) if m else 0
        log.info("rtde_control uploaded (%d bytes, register offset %d)", len(text), offset)
        self.ctl.start_script(offset)


def _build_cell(cell_config: str | Path | None, state: str | Path | None) -> Cell:
    return Cell(CellConfig.load(Path(cell_config) if cell_config else None),
                shared_state=Path(state) if state else None)


def serve(host: str, cell: Any = None, version: str = "5.11.0", state: str | Path | None = None) -> None:
    """Run the fake controller until SIGTERM/SIGINT; `cell` is a Cell, a cell TOML path, or None (default)."""
    if cell is None or isinstance(cell, (str, Path)):
        cell = _build_cell(cell, state)
    ctl = FakeURController(host, cell, version)
    ctl.start()
    # A handler only queues its action (list.append takes no lock) and the main loop runs it: run in the
    # handler, Event.set() or a cell lock could be wanted while the interrupted main thread holds it - a
    # deadlock that left `sim cell` deaf to SIGTERM. The wakeup fd ends the loop's wait at once.
    pending: list[Callable[[], None]] = []
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_r, False)
    os.set_blocking(wake_w, False)
    in_main = threading.current_thread() is threading.main_thread()
    if in_main:
        signal.set_wakeup_fd(wake_w)
        for sig, action in ((signal.SIGUSR1, ctl.protective_stop), (signal.SIGUSR2, ctl.drop_connections),
                            (signal.SIGTERM, ctl.stop), (signal.SIGINT, ctl.stop)):
            signal.signal(sig, lambda *_, act=action: pending.append(act))
    ports = [RTDE_PORT] + [DASHBOARD_PORT] * ctl.has_dashboard + [SCRIPT_PORT] * ctl.has_script_port
    print(f"ur_controller: ready on {ctl.host} ports {','.join(map(str, ports))} "
          f"version {'.'.join(map(str, ctl.version))}", flush=True)
    try:
        while not ctl.stopped:
            select.select([wake_r], [], [], 0.2)
            with contextlib.suppress(BlockingIOError):
                os.read(wake_r, 4096)
            while pending:
                pending.pop(0)()
    finally:
        if in_main:
            signal.set_wakeup_fd(-1)
        os.close(wake_r)
        os.close(wake_w)
