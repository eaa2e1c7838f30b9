"""Issue 14: a signal to the whole foreground process group (Ctrl-C, a hang-up, a closed terminal) stops the
arm, as one to the main process alone does.

Real processes: `localcal sim cell` moving in real time, and `localcal robot move` / `localcal run` in a
pseudo-terminal as its own session and foreground process group (the terminal is its controlling tty), so
os.killpg() delivers what the terminal driver delivers for Ctrl-C or a hang-up: the signal reaches every
process of the group, the ur-rtde workers included. The test reads the arm back through ur-rtde's own
RTDEReceiveInterface, a second client of the controller.
"""

from __future__ import annotations

import fcntl
import os
import select
import signal
import subprocess
import sys
import termios
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from collector.services.demo import sim_cell_process

rtde_receive = pytest.importorskip("rtde_receive")

pytestmark = [pytest.mark.sim, pytest.mark.timeout(90)]
REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
REST_RAD_S = 1e-3  # every joint slower than this: at rest
REST_WITHIN_S = 0.5  # the bound: at rest this soon after the signal


def wait_for(cond, timeout_s: float, what: str, period_s: float = 0.005):
    """Poll cond() until it returns something true; its value. AssertionError past the deadline."""
    deadline = time.monotonic() + timeout_s
    while True:
        got = cond()
        if got:
            return got
        assert time.monotonic() < deadline, f"timed out after {timeout_s} s waiting for {what}"
        time.sleep(period_s)


class Terminal:
    """A command on a fresh pseudo-terminal: its own session, process group and controlling tty."""

    def __init__(self, argv: list[str]) -> None:
        self.master: int | None
        self.master, slave = os.openpty()

        def take_tty() -> None:  # runs after setsid(): the slave on fd 0 becomes the controlling terminal
            fcntl.ioctl(0, termios.TIOCSCTTY, 0)

        self.proc = subprocess.Popen(argv, cwd=REPO, env=ENV, stdin=slave, stdout=slave, stderr=slave,
                                     start_new_session=True, preexec_fn=take_tty)
        os.close(slave)
        self.pgid = self.proc.pid  # a session leader leads its process group
        self._out = bytearray()

    def read_available(self) -> str:
        while self.master is not None and select.select([self.master], [], [], 0)[0]:
            try:
                chunk = os.read(self.master, 65536)
            except OSError:  # EIO: every process holding the slave has ended
                break
            if not chunk:
                break
            self._out += chunk
        return self._out.decode(errors="replace")

    def finish(self, timeout_s: float = 20.0) -> tuple[int, str]:
        """Exit code and everything printed (the terminal merges stdout and stderr)."""
        deadline = time.monotonic() + timeout_s
        while self.proc.poll() is None and time.monotonic() < deadline:
            if self.master is None:
                time.sleep(0.05)  # the terminal is gone: only the exit is left to wait for
                continue
            select.select([self.master], [], [], 0.05)
            self.read_available()
        if self.proc.poll() is None:
            self.kill()
        code = self.proc.wait(timeout=5)
        text = self.read_available().replace("\r\n", "\n")
        return code, text

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.pgid, signal.SIGKILL)
            self.proc.wait(timeout=5)

    def hang_up(self) -> None:
        """Close the terminal (its window closed, the ssh link lost): the kernel hangs up the session."""
        os.close(self.master)
        self.master = None

    def close(self) -> None:
        self.kill()
        if self.master is not None:
            os.close(self.master)


STARTUP_S = 60.0  # generous for a loaded machine, and inside this module's 90-s test timeout


@contextmanager
def sim_cell(cell_file: Path) -> Iterator[tuple[str, str]]:
    """`localcal sim cell` started as the demo starts it (collector.services.demo.sim_cell_process: on a
    loopback address of its own, waited on until its controller says it is ready, a clear error if it
    exits or is not ready within STARTUP_S); yields (robot URL, tracker URL)."""
    with sim_cell_process(cell_file, timeout_s=STARTUP_S) as (robot, tracker, _proc):
        yield robot, tracker


@pytest.fixture(scope="module")
def real_time_cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, str, object]]:
    """`localcal sim cell` moving in real time, shared by this file's tests (each starts where the last
    one stopped); yields (robot URL, tracker URL, a receive interface)."""
    cell_file = tmp_path_factory.mktemp("cell") / "cell.toml"
    cell_file.write_text("[motion]\ntime_scale = 1.0\nsettle_s = 0.02\n")
    with sim_cell(cell_file) as (robot, tracker):
        rcv = rtde_receive.RTDEReceiveInterface(robot[len("ur://"):], 125.0)
        try:
            yield robot, tracker, rcv
        finally:
            rcv.disconnect()


def moving(rcv: object, q0: np.ndarray) -> bool:
    return bool(np.abs(np.array(rcv.getActualQ()) - q0).max() > np.radians(1.0))


def at_rest_after(rcv: object, t_signal: float, timeout_s: float = 5.0) -> tuple[float, np.ndarray]:
    """(seconds from the signal until the arm is at rest, the joints then): at rest = every joint speed
    under REST_RAD_S in two readings 40 ms apart with the joints unchanged between them."""
    def rest() -> tuple[float, np.ndarray] | None:
        q1, qd1 = np.array(rcv.getActualQ()), np.array(rcv.getActualQd())
        t = time.monotonic()
        if np.abs(qd1).max() >= REST_RAD_S:
            return None
        time.sleep(0.04)  # the second reading of the pair, not a wait for an event
        q2, qd2 = np.array(rcv.getActualQ()), np.array(rcv.getActualQd())
        if np.abs(qd2).max() < REST_RAD_S and np.abs(q2 - q1).max() < 1e-5:
            return t - t_signal, q2
        return None

    return wait_for(rest, timeout_s, "the arm to come to rest")


def localcal_argv(*args: str) -> list[str]:
    return [sys.executable, "-m", "collector", *args]


# ---- localcal robot move ------------------------------------------------------------------------------

def start_move(robot: str, rcv: object) -> tuple[np.ndarray, Terminal]:
    """`localcal robot move` of joint 1 by 40 deg at 10 deg/s (4 s) on a terminal; (start joints, it)."""
    q0 = np.array(rcv.getActualQ())
    target = ",".join(f"{v:.4f}" for v in np.degrees(q0) + np.array([40.0, 0, 0, 0, 0, 0]))
    return q0, Terminal(localcal_argv("robot", "move", robot, "--joints", target, "--speed-deg-s", "10",
                                      "--model", "ur10"))


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGHUP], ids=lambda s: s.name)
def test_a_signal_to_the_whole_group_stops_a_robot_move(real_time_cell: tuple, sig: signal.Signals) -> None:
    """Ctrl-C or a hang-up to the group: at rest within the bound, short of the target, and the one
    line says so only because the arm was read back at rest."""
    robot, _, rcv = real_time_cell
    q0, term = start_move(robot, rcv)
    try:
        wait_for(lambda: moving(rcv, q0), 20, "the arm to move")
        os.killpg(term.pgid, sig)
        rest_s, q_end = at_rest_after(rcv, time.monotonic())
        code, text = term.finish()
    finally:
        term.close()
    print(f"at rest {rest_s:.3f} s after {sig.name}")
    assert rest_s < REST_WITHIN_S, f"at rest {rest_s:.3f} s after {sig.name}"
    assert np.degrees(q_end[0] - q0[0]) < 40.0 - 1.0, "the arm went on to its target"
    lines = [s for s in text.splitlines() if s.strip()]
    assert code == 128 + sig, text
    assert "stop at exit failed" not in text and "Traceback" not in text, text
    assert "everything measured so far is kept" not in text, text  # nothing is measured by a move
    assert len(lines) == 1 and lines[0].startswith("localcal: error: "), text
    assert "the arm was stopped: read back at rest at joints_deg " in lines[0], text


# ---- localcal run -------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def plan_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small campaign (`localcal plan`: one target, its fiducials) at 10 deg/s."""
    out = tmp_path_factory.mktemp("plan")
    res = subprocess.run(localcal_argv("plan", "--sample-targets", "1", "--seed", "3", "--robot", "ur10",
                                       "--samples", "4", "--settle-s", "0", "--speed-deg-s", "10",
                                       "--accel-deg-s2", "20", "-o", str(out)),
                         cwd=REPO, env=ENV, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    return out / "plan.json"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGHUP], ids=lambda s: s.name)
def test_a_signal_to_the_whole_group_stops_a_run(real_time_cell: tuple, plan_file: Path, tmp_path: Path,
                                                 sig: signal.Signals) -> None:
    """`localcal run` (its engine stops via stop_on_signals): the same bound, and the stop is recorded."""
    from calib.plan import load_plan
    from collector.campaign import session as sessions

    robot, tracker, rcv = real_time_cell
    q0 = np.array(rcv.getActualQ())
    folder = tmp_path / "session"
    term = Terminal(localcal_argv("run", str(folder), "--plan", str(plan_file), "--robot", robot, "--tracker",
                                  tracker))
    try:
        wait_for(lambda: moving(rcv, q0), 30, "the arm to move")
        os.killpg(term.pgid, sig)
        rest_s, q_end = at_rest_after(rcv, time.monotonic())
        code, text = term.finish()
    finally:
        term.close()
    off = np.abs(np.asarray(load_plan(plan_file).q_rad) - q_end).max(axis=1)
    reason = sessions.info(folder)["segments"][-1]["stop_reason"]
    print(f"at rest {rest_s:.3f} s after {sig.name}")
    assert rest_s < REST_WITHIN_S, f"at rest {rest_s:.3f} s after {sig.name}"
    assert off.min() > np.radians(0.5), "the arm went on to a planned pose"
    assert code != 0 and "Traceback" not in text, text
    assert reason == {signal.SIGINT: "interrupted", signal.SIGHUP: "signal SIGHUP"}[sig], (reason, text)


def test_closing_the_terminal_stops_a_robot_move(real_time_cell: tuple) -> None:
    """The terminal itself goes away mid-move: nobody is left to read a message, but the arm stops."""
    robot, _, rcv = real_time_cell
    q0, term = start_move(robot, rcv)
    try:
        wait_for(lambda: moving(rcv, q0), 20, "the arm to move")
        term.hang_up()
        rest_s, q_end = at_rest_after(rcv, time.monotonic())
        code, _ = term.finish()
    finally:
        term.close()
    print(f"at rest {rest_s:.3f} s after the hang-up")
    assert rest_s < REST_WITHIN_S, f"at rest {rest_s:.3f} s after the hang-up"
    assert np.degrees(q_end[0] - q0[0]) < 40.0 - 1.0, "the arm went on to its target"
    assert code != 0
