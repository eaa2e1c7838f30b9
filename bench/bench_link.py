"""Link benchmarks: how fast measurements cross the device links, and what CPU they cost.

Run: .venv/bin/python bench/bench_link.py            (all sections present)
     .venv/bin/python bench/bench_link.py tracker    (one section)

Tracker section: SerialTracker <-> TrackerEmulator over a real pseudo-terminal. A pty has no speed of its
own, so "paced" rows make the emulator pace its writes at 10 bits per byte of the nominal baud (what a real
RS-232 line at that rate would carry); "unpaced" rows show what the pty and the two sides can do at most.
samples/s counts valid samples accepted by the client (wall clock, 50-sample measurements cycling over the
three holders). wall/wire = wall time over the wire time of the bytes the client received (10 bits a byte
at the nominal baud): paced rows must be >= 1 (tests/test_serial_tracker.py checks >= 0.9 with slack).
CPU is time.thread_time of each side's thread (client = this thread, server = the pty thread); process CPU
is time.process_time of the whole process (both sides plus the rest).
Faults: notes = entries in Measurement.faults, injected = the emulator's log. The two are not meant to be
equal: a bad line gives two notes (it is discarded, and its sample is counted again in "k of N samples
lost in transit"), three dropped lines in one burst give one note, a truncated last line gives a timeout
and then "stale input discarded", a latency fault shorter than the timeout gives none (44 notes for 43
injected at seed 5 is a coincidence of these, not a miscount nor an extra fault). The check that means
something is per measurement: "meas det/inj" = measurements with at least one note / measurements with
at least one damaging fault injected (must be equal), and
"false" = measurements with notes but nothing injected (must be 0).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass

MIXED_FAULTS = dict(p_drop=0.01, p_garbage=0.01, p_truncate=0.01, p_bad_crc=0.01, p_corrupt=0.01,
                    p_beam=0.02, p_latency=0.02, latency_s=0.01)


@dataclass
class TrackerRow:
    baud: int
    paced: bool
    faults: str
    samples: int
    wall_s: float
    client_cpu_s: float
    server_cpu_s: float
    process_cpu_s: float
    faults_seen: int  # notes in Measurement.faults
    faults_injected: int
    bytes_in: int
    meas_injected: int = 0  # measurements with a damaging fault injected
    meas_detected: int = 0  # ... of those, with at least one note
    meas_false: int = 0  # measurements with notes but no fault injected

    @property
    def wire_s(self) -> float:
        return self.bytes_in * 10 / self.baud

    @property
    def rate(self) -> float:
        return self.samples / self.wall_s


def run_tracker_link(
    baud: int, paced: bool, faulty: bool, n_measures: int, n_samples: int = 50
) -> TrackerRow:
    from drivers.serial_tracker import SerialTracker
    from drivers.sim.cell import Cell
    from drivers.sim.tracker_emulator import FaultPlan, serve_pty

    plan = FaultPlan(seed=5, **MIXED_FAULTS) if faulty else None
    server = serve_pty(Cell(), plan, baud=baud, byte_time=paced).start()
    try:
        timeout = max(0.2, 3 * 60 * 10 / baud)  # a few line times, never below 0.2 s
        emu = server.emulator
        with SerialTracker(server.path, baudrate=baud, timeout_s=timeout, retries=6, state_wait_s=0.0) as t:
            seen, n0 = 0, t.link.bytes_in
            inj = det = false = 0
            c0, p0, s0, w0 = time.thread_time(), time.process_time(), server.cpu_s, time.perf_counter()
            for i in range(n_measures):
                k0 = len(emu.injected)
                notes = len(t.measure(1 + i % 3, n_samples).faults)
                damaged = any(kind != "latency" for _, kind in emu.injected[k0:])
                seen += notes
                inj += damaged
                det += damaged and notes > 0
                false += notes > 0 and not damaged
            wall = time.perf_counter() - w0
            client, proc, srv = time.thread_time() - c0, time.process_time() - p0, server.cpu_s - s0
            received = t.link.bytes_in - n0
    finally:
        server.close()
    return TrackerRow(baud, paced, "mixed 1-2 %" if faulty else "none", n_measures * n_samples, wall,
                      client, srv, proc, seen, len(emu.injected), received, inj, det, false)


def bench_tracker(n_measures: int = 12) -> list[TrackerRow]:
    from drivers.sim.tracker_emulator import MAX_BAUD

    rows = [run_tracker_link(baud, paced, faulty, n_measures)
            for baud, paced in ((115200, True), (MAX_BAUD, True), (MAX_BAUD, False))
            for faulty in (False, True)]
    print("\nTracker link: SerialTracker <-> emulator on a pseudo-terminal, 50-sample measurements")
    head = (f"{'baud':>8} {'paced':>6} {'faults':>12} {'samples':>8} {'wall_s':>7} {'samples/s':>10} "
            f"{'client_cpu_s':>12} {'server_cpu_s':>12} {'proc_cpu_s':>10} {'us_cpu/sample':>13} "
            f"{'notes/inj':>11} {'meas det/inj':>12} {'false':>5} {'wall/wire':>9}")
    print(head)
    print("-" * len(head))
    for r in rows:
        per = 1e6 * (r.client_cpu_s + r.server_cpu_s) / r.samples
        print(f"{r.baud:>8} {'yes' if r.paced else 'no':>6} {r.faults:>12} {r.samples:>8} {r.wall_s:>7.2f} "
              f"{r.rate:>10.0f} {r.client_cpu_s:>12.3f} {r.server_cpu_s:>12.3f} {r.process_cpu_s:>10.3f} "
              f"{per:>13.1f} {r.faults_seen:>5}/{r.faults_injected:<5} "
              f"{r.meas_detected:>6}/{r.meas_injected:<5} "
              f"{r.meas_false:>5} {r.wall_s / r.wire_s:>9.2f}")
    return rows


# --- UR ---
# The UR engineer adds `bench_ur()` here (same style: a function that prints its table and returns its rows).
# UR section: URRobot (ur-rtde, this process) <-> the fake UR controller (its own process, Cell at
# time_scale 1, 500 Hz RTDE streams). overhead = wall time of move_joints - the simulated trapezoid time.
# Fake CPU is the controller process's utime+stime from /proc over the moves (and over an idle second).


@dataclass
class URRow:
    move: int
    dist_rad: float
    sim_s: float
    wall_s: float

    @property
    def overhead_ms(self) -> float:
        return 1e3 * (self.wall_s - self.sim_s)


def _proc_cpu_s(pid: int) -> float:
    import os

    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _trapezoid_s(d: float, v: float, a: float) -> float:
    """The fake's move time: its path peaks at no more than the commanded speed and acceleration."""
    from drivers.sim.ur_controller import sim_move_time_s

    return sim_move_time_s(d, v, a)


def bench_ur(
    n_moves: int = 6, host: str = "127.0.0.60", speed: float = 1.0, accel: float = 2.0
) -> list[URRow]:
    import subprocess
    import tempfile
    from pathlib import Path

    import numpy as np

    from calib.kinematics import RobotModel
    from drivers.base import MotionLimits
    from drivers.ur.robot import URRobot

    repo = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as tmp:
        toml = Path(tmp) / "cell.toml"
        toml.write_text("[motion]\ntime_scale = 1.0\nsettle_s = 0.0\n")
        proc = subprocess.Popen([sys.executable, "-m", "collector", "sim", "ur", "--host", host, "--cell",
                                 str(toml)], cwd=repo, stdout=subprocess.PIPE, text=True)
        try:
            if not proc.stdout.readline().startswith("ur_controller: ready"):
                raise RuntimeError("the fake UR controller did not start")
            m = RobotModel.load("ur10")
            robot = URRobot(host, MotionLimits(m.lower_rad, m.upper_rad, speed, accel))
            robot.connect()
            rng = np.random.default_rng(0)
            rows = []
            c0, w0 = _proc_cpu_s(proc.pid), time.perf_counter()
            for i in range(n_moves):
                q_now = robot.read_joints()
                q = rng.uniform(-0.8, 0.8, 6)
                d = float(np.abs(q - q_now).max())
                t0 = time.perf_counter()
                robot.move_joints(q, speed, accel)
                rows.append(URRow(i + 1, d, _trapezoid_s(d, speed, accel), time.perf_counter() - t0))
            move_cpu, move_wall = _proc_cpu_s(proc.pid) - c0, time.perf_counter() - w0
            c1 = _proc_cpu_s(proc.pid)
            time.sleep(1.0)
            idle_cpu = _proc_cpu_s(proc.pid) - c1
            robot.close()
        finally:
            proc.terminate()
            proc.wait(timeout=5)
    print("\nUR link: URRobot (ur-rtde) <-> fake UR controller, Cell time_scale 1, "
          f"moveJ {speed} rad/s {accel} rad/s^2")
    head = f"{'move':>4} {'dist_rad':>8} {'sim_s':>7} {'wall_s':>7} {'overhead_ms':>11}"
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r.move:>4} {r.dist_rad:>8.3f} {r.sim_s:>7.3f} {r.wall_s:>7.3f} {r.overhead_ms:>11.1f}")
    over = np.array([r.overhead_ms for r in rows])
    print(f"overhead median {np.median(over):.1f} ms, max {over.max():.1f} ms")
    print(f"fake controller CPU: {100 * move_cpu / move_wall:.1f} % of one core while moving "
          f"({move_cpu:.2f} s over {move_wall:.1f} s), {100 * idle_cpu:.1f} % idle-streaming "
          "(2 RTDE streams at 500 Hz)")
    return rows


SECTIONS = ("tracker", "ur")


def main(argv: list[str] | None = None) -> None:
    wanted = (argv if argv is not None else sys.argv[1:]) or list(SECTIONS)
    for name in wanted:
        fn = globals().get(f"bench_{name}")
        if fn is None:
            print(f"(no {name} section in this file yet)")
            continue
        fn()


if __name__ == "__main__":
    main()
