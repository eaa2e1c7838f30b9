"""One simulated robot cell: an arm with hidden kinematic errors, a plate of three SMRs, a laser tracker.

The fake robot, the loopback UR controller, the fake tracker and the serial tracker emulator all sit on
a `Cell`, so what the tracker reads is what the arm's *true* pose implies (ophyd-sim style coupling).

Physics, in the order it is applied to a commanded joint vector q (encoder reading):
  1. gravity compliance: joints deflect by compliance * gravity torque (lumped link masses), dq(q);
  2. hidden kinematic errors: the true arm is `model.perturbed(joint offsets, placement errors)`,
     all drawn from `config.seed`, so two processes built from the same config have the same arm;
  3. repeatability: a small random flange displacement per arrival, drawn from (seed, the move's target
     joints rounded to 1e-9 rad and hashed, how many times the arm has arrived there and left before), so
     each cycle of an ISO 9283 test lands elsewhere; a command to the target the arm is at or heading to
     continues that arrival (same draw), as does one after a stop short of it (it never arrived);
     set_joints (a teleport for tests) draws from the move counter. The arrival counts live in the
     commanding process (a fresh simulator starts them at zero);
  4. the tracker sees the SMR centres through Y^-1 (Y: tracker frame -> robot base), with a
     per-measurement error (point noise + ppm of range) and per-sample noise on top, drawn from
     (seed, the move's key, holder, the how-many-th measurement of that holder since the move);
  5. tracker drift: `[tracker] drift_mm_per_h` [x, y, z] (tracker frame) times the elapsed simulated
     time (sim_time_s: wall time / time_scale since the state was made, or with time_scale 0 the sum
     of the simulated move and settle times) is added to every measurement (drift_mm()).
  6. an optional fixed nest SMR, `[tracker] nest_mm` [x, y, z] (tracker frame, off the arm): measured with
     the tracker's point and sample noise and its drift (measure_nest), for drift checks that do not move
     the robot. locate(aim, radius) says which reflector (a holder 1..3, NEST 0) an aiming tracker finds
     within `radius` of where it pointed, as a real tracker's search does.

Measurement determinism: what the tracker reads at a pose depends on the pose, how many times the arm
arrived there before, and the measurement's rank there, never on how many moves or measurements came
before, so a campaign resumed in a new process (or against a simulator that kept running) records the same
values an uninterrupted one does (a campaign visits each pose once; a test that revisits poses, as the ISO
cycles do, is reproduced when resumed against the simulator that kept running).

API (what the fakes, the UR controller and the tracker emulator use):
  CellConfig.load(path | None) / .default() / .replace(**fields); Cell(config, shared_state=None)
  .model (nominal RobotModel), .true_model, .n_joints, .X, .Y, .holders_mm
  .command_joints(q, speed, accel) -> wall duration s   .set_joints(q)   .halt(decel=None) -> s to rest
  .actual_joints()  .motion_state() -> (t, q, qd, qdd)  .target_joints()  .is_moving()
  .wait_until_settled(timeout_s)  .move_count  .wait_for_move(count, timeout_s)
  .trigger_protective_stop()  .clear_protective_stop()  .in_protective_stop
  .measure(holder, n_samples, rng=None) -> (samples_mm (n, 3), TrackerState)   .set_beam_blocked(bool)
  .locate(aim_mm, radius_mm) -> holder 1..3 | NEST | None   .measure_nest(n_samples, rng=None)
  .smr_visible(q (..., n)) -> (..., 3) bool   .deflection(q)   .true_flange(q)   .truth() -> CellTruth
  .close()

Shared state: with `shared_state=path` the dynamic state (joints, motion timing, move counter, stop
flags) lives in a small memory-mapped file guarded by flock, so two processes see the same arm. An
existing file of the right size is attached as it is; a missing or foreign one is initialised at home.
set_beam_blocked() and the per-holder measurement counters (reset when the move key changes) stay per
process.
Motion: a synchronized trapezoidal (or triangular) velocity profile along the straight joint-space path,
peaking at exactly the commanded speed and acceleration on the joint that travels farthest; a
decelerating halt follows the same path down to rest. qd and qdd are its exact derivatives.
Times use time.monotonic(), which is system-wide on Linux (a test may hand Cell its own clock). Units:
mm and radians inside; the TOML file uses mm and degrees (field names say so).
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import mmap
import os
import threading
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from calib import se3
from calib.errors import InputError
from calib.kinematics import RobotModel
from calib.motion import trapezoid_time_s
from calib.plan_checks import Plane
from calib.triplet import plate_frame  # X is the EE frame of this function on the true holders
from calib.true_arm import TrueArm
from calib.visibility import TrackerView, beam_report
from drivers.base import NEST_HOLDER, MotionRejected, ProtectiveStop, TrackerState

DEFAULT_CONFIG = Path(__file__).with_name("default_cell.toml")
NEST = NEST_HOLDER  # the reflector id of the fixed nest SMR (holders are 1..3)
_MAGIC = float(0x10CA1CE11)


@dataclass
class CellConfig:
    """Everything about a simulated cell; the TOML file has sections [robot] [plate] [tracker] [motion]."""

    # [robot]
    model: str = "ur10"
    seed: int = 1
    joint_offset_std_deg: float = 0.02
    link_length_std_mm: float = 0.3
    twist_std_deg: float = 0.02
    compliance_deg_per_nm: float = 2.0e-4  # joint deflection per N·m of gravity torque
    link_masses_kg: list[float] = field(default_factory=list)  # per link, at its distal joint; [] = 3 kg
    payload_kg: float = 0.8  # plate + SMRs, at the flange
    repeatability_mm: float = 0.05  # ISO 9283 RP (mean + 3 std of distance to the mean)
    home_deg: list[float] = field(default_factory=list)  # start joints; [] = all zero
    # [plate]
    holders_mm: list[list[float]] = field(
        default_factory=lambda: [[70.0, 0.0, 30.0], [-35.0, 62.0, 30.0], [-42.0, -50.0, 30.0]]
    )  # three 12.7 mm SMR holder centres in the flange frame
    smr_facing: list[float] = field(default_factory=lambda: [0.0, 0.0, 1.0])  # SMR aperture axis (flange)
    # [tracker]
    tracker_position_mm: list[float] = field(default_factory=lambda: [2200.0, 400.0, 600.0])
    tracker_rpy_deg: list[float] = field(default_factory=lambda: [0.0, 0.0, 170.0])  # Rz(y) Ry(p) Rx(r)
    point_noise_mm: float = 0.010  # per-measurement error std per axis (does not average away)
    ppm: float = 2.0  # distance-dependent error std, parts per million of the range (radial)
    sample_noise_mm: float = 0.020  # per-sample noise std per axis (averages away)
    acceptance_half_angle_deg: float = 30.0
    min_range_mm: float = 500.0
    max_range_mm: float = 20000.0
    link_radius_mm: float = 60.0  # links as capsules for line-of-sight blocking
    los_clearance_mm: float = 150.0  # the first part of the beam (near the plate) is not checked
    beam_break_probability: float = 0.0  # random beam breaks per measurement
    identity: str = "SIMTRACKER,localcal-sim,0001"
    drift_mm_per_h: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # tracker frame drift
    nest_mm: list[float] = field(default_factory=list)  # a fixed nest SMR, tracker frame; [] = none
    # [motion]
    time_scale: float = 0.0  # wall seconds per simulated second; 0 = instantaneous
    settle_s: float = 0.3  # after motion the tracker is NOT_LOCKED this long (scaled by time_scale)
    protective_stop_every: int = 0  # every Nth move stops halfway in protective stop; 0 = never
    protective_stop_probability: float = 0.0  # per-move chance of the same
    # [[planes]]: floor, tables, walls the arm must keep clear of (calib.plan_checks.Plane, base frame)
    planes: list[dict] = field(default_factory=list)

    @classmethod
    def default(cls) -> CellConfig:
        return cls.from_dict(_read_flat(DEFAULT_CONFIG), source=str(DEFAULT_CONFIG))

    @classmethod
    def load(cls, path: str | Path | None = None) -> CellConfig:
        """Read a TOML cell file (sections [robot] [plate] [tracker] [motion]); None = the shipped default.

        A partial file changes only what it names: every other value is the shipped cell's. Per-joint
        lists of the shipped UR10 (home_deg, link_masses_kg) are dropped when the file names another
        model without giving its own."""
        if path is None:
            return cls.default()
        path = Path(path)
        flat = _read_flat(path)
        base = _read_flat(DEFAULT_CONFIG)
        if "model" in flat and flat["model"] != base.get("model"):
            for name in ("home_deg", "link_masses_kg"):
                base.pop(name, None)
        return cls.from_dict(base | flat, source=str(path))

    @classmethod
    def from_dict(cls, values: dict[str, object], source: str = "config") -> CellConfig:
        """Build from field names, checking types and shapes (one-line ValueError naming the field)."""
        cfg = cls()
        for name, value in values.items():
            default = getattr(cfg, name, None)
            if name not in _FIELDS:
                raise InputError(f"{source}: unknown cell setting '{name}'")
            if isinstance(default, bool) or isinstance(default, str):
                ok = isinstance(value, type(default))
            elif isinstance(default, int):
                ok = isinstance(value, int) and not isinstance(value, bool)
            elif isinstance(default, float):
                ok = isinstance(value, (int, float)) and not isinstance(value, bool)
                value = float(value) if isinstance(value, (int, float)) and ok else value
            else:
                ok = isinstance(value, list)
            if not ok:
                raise InputError(f"{source}: {_key(name)} = {value!r} has the wrong type")
            setattr(cfg, name, value)
        cfg.validate(source)
        cfg.check_robot(source)
        return cfg

    def validate(self, source: str = "config") -> None:
        def need(cond: bool, what: str) -> None:
            if not cond:
                raise InputError(f"{source}: {what}")

        for name in ("link_masses_kg", "home_deg", "holders_mm", "smr_facing", "tracker_position_mm",
                     "tracker_rpy_deg", "drift_mm_per_h", "nest_mm"):
            try:
                values = np.asarray(getattr(self, name), dtype=float)
            except (TypeError, ValueError):
                values = np.array([np.nan])
            need(bool(np.all(np.isfinite(values))), f"{_key(name)} must hold numbers only")
        need(self.seed >= 0, f"seed must be >= 0, got {self.seed}")
        need(np.shape(self.holders_mm) == (3, 3), f"holders_mm must be 3 [x, y, z] points: {self.holders_mm}")
        need(len(self.smr_facing) == 3 and bool(np.linalg.norm(self.smr_facing) > 0), "bad smr_facing")
        need(len(self.tracker_position_mm) == 3, "tracker position_mm must be [x, y, z]")
        need(len(self.tracker_rpy_deg) == 3, "tracker rpy_deg must be [roll, pitch, yaw]")
        need(len(self.drift_mm_per_h) == 3, "[tracker] drift_mm_per_h must be [x, y, z] (mm per hour)")
        need(len(self.nest_mm) in (0, 3), "[tracker] nest_mm must be [x, y, z] (mm, tracker frame)")
        need(all(m >= 0 for m in self.link_masses_kg), "[robot] link_masses_kg must be >= 0")
        for name in ("joint_offset_std_deg", "link_length_std_mm", "twist_std_deg", "compliance_deg_per_nm",
                     "repeatability_mm", "point_noise_mm", "ppm", "sample_noise_mm", "time_scale", "settle_s",
                     "payload_kg", "link_radius_mm", "los_clearance_mm"):
            need(getattr(self, name) >= 0, f"{name} must be >= 0, got {getattr(self, name)}")
        need(0 < self.acceptance_half_angle_deg <= 90, "acceptance_half_angle_deg must be in (0, 90]")
        need(0 <= self.min_range_mm < self.max_range_mm, "need 0 <= min_range_mm < max_range_mm")
        need(0 <= self.beam_break_probability <= 1, "beam_break_probability must be in [0, 1]")
        need(0 <= self.protective_stop_probability <= 1, "protective_stop_probability must be in [0, 1]")
        need(self.protective_stop_every >= 0, "protective_stop_every must be >= 0")
        for k, plane in enumerate(self.planes):
            Plane.from_json(plane, f"{source}: [[planes]] {k + 1}")

    def check_robot(self, source: str = "config") -> None:
        """The model exists and the per-joint lists fit it (one-line ValueError naming the file and key)."""
        try:
            n = RobotModel.load(self.model).n_joints
        except Exception as exc:  # noqa: BLE001 - KinematicsError, URDF parse errors: one line either way
            raise InputError(f"{source}: [robot] model: {' '.join(str(exc).split())}") from None
        for name in ("link_masses_kg", "home_deg"):
            k = len(getattr(self, name))
            if k not in (0, n):
                raise InputError(f"{source}: [robot] {name} has {k} values, the {self.model} has {n} joints")

    def replace(self, **changes: Any) -> CellConfig:
        """A copy with some fields changed (validated: the values are the caller's, checked here)."""
        cfg = dataclasses.replace(self, **changes)
        cfg.validate("replace()")
        cfg.check_robot("replace()")
        return cfg


def _read_flat(path: Path) -> dict[str, object]:
    """A cell TOML file as field names -> values (sections checked, one-line errors naming file and key)."""
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"cell config {path} not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML: {exc}") from None
    flat: dict[str, object] = {}
    for section, body in data.items():
        if section == "seed" and not isinstance(body, dict):
            flat["seed"] = body
            continue
        if section == "planes" and isinstance(body, list):
            flat["planes"] = body
            continue
        if section not in _SECTIONS or not isinstance(body, dict):
            raise InputError(f"{path}: unknown section [{section}] (known: {', '.join(_SECTIONS)})")
        for key, value in body.items():
            if key not in _SECTIONS[section]:
                raise InputError(f"{path}: [{section}] has no key '{key}'")
            flat[_tracker_key(key) if section == "tracker" else key] = value
    return flat


_FIELDS = {f.name for f in dataclasses.fields(CellConfig)}
_SECTIONS = {
    "robot": {"model", "seed", "joint_offset_std_deg", "link_length_std_mm", "twist_std_deg",
              "compliance_deg_per_nm", "link_masses_kg", "payload_kg", "repeatability_mm", "home_deg"},
    "plate": {"holders_mm", "smr_facing"},
    "tracker": {"position_mm", "rpy_deg", "point_noise_mm", "ppm", "sample_noise_mm",
                "acceptance_half_angle_deg", "min_range_mm", "max_range_mm", "link_radius_mm",
                "los_clearance_mm", "beam_break_probability", "identity", "drift_mm_per_h",
                "nest_mm"},
    "motion": {"time_scale", "settle_s", "protective_stop_every", "protective_stop_probability"},
}


def _tracker_key(key: str) -> str:
    return {"position_mm": "tracker_position_mm", "rpy_deg": "tracker_rpy_deg"}.get(key, key)


def _key(name: str) -> str:
    """A field as the TOML file names it: '[tracker] position_mm'."""
    for section, keys in _SECTIONS.items():
        for key in keys:
            if (_tracker_key(key) if section == "tracker" else key) == name:
                return f"[{section}] {key}"
    return name


@dataclass(frozen=True)
class CellTruth:
    """What the simulator knows and a calibration must estimate (mm, radians)."""

    X: np.ndarray  # (4,4) flange -> plate end-effector frame
    Y: np.ndarray  # (4,4) tracker (sensor) frame -> robot base
    true_model: RobotModel  # the arm with its hidden errors (compliance not included)
    holders_mm: np.ndarray  # (3,3) holder centres in the flange frame
    smr_true_mm: np.ndarray  # (3,3) current true SMR centres in the tracker frame
    flange_true: np.ndarray  # (4,4) current true flange pose in the base (compliance + repeatability)
    q_rad: np.ndarray  # (n,) current encoder joints
    deflection_rad: np.ndarray  # (n,) current gravity deflection
    joint_offsets_rad: np.ndarray  # (n,) hidden joint zero offsets
    placement_errors: np.ndarray  # (n+1, 6) hidden placement errors [mm, rotvec rad]


def rpy_matrix(rpy_rad: ArrayLike) -> np.ndarray:
    """Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = np.asarray(rpy_rad, dtype=float)
    return se3.exp_so3([0, 0, y]) @ se3.exp_so3([0, p, 0]) @ se3.exp_so3([r, 0, 0])


class _State:
    """The dynamic state as a float64 vector, in memory or in a shared memory-mapped file (flock'ed)."""

    # magic, n, move_counter, pstop, stop_pending, t_start, duration, settle, move key, and the motion's
    # velocity profile: accel-phase and decel-phase fractions of its duration, initial speed x duration;
    # the clock when the state was made, the simulated seconds of motion and settling so far
    HEAD = 14

    def __init__(self, n: int, path: Path | None, home: np.ndarray, now: float = 0.0):
        self.n = n
        self.now = now
        size = self.HEAD + 2 * n
        self._fd: int | None = None
        if path is None:
            self.buf = np.zeros(size)
            self._init(home)
            return
        path = Path(path)
        self._fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        fcntl.flock(self._fd, fcntl.LOCK_EX)
        try:
            fresh = os.fstat(self._fd).st_size != size * 8
            if fresh:
                os.ftruncate(self._fd, size * 8)
            self._mm = mmap.mmap(self._fd, size * 8)
            self.buf = np.frombuffer(self._mm, dtype=np.float64, count=size)
            if fresh or self.buf[0] != _MAGIC or int(self.buf[1]) != n:
                self._init(home)
        finally:
            fcntl.flock(self._fd, fcntl.LOCK_UN)

    def _init(self, home: np.ndarray) -> None:
        self.buf[:] = 0.0
        self.buf[self.HEAD : self.HEAD + self.n] = home
        self.buf[self.HEAD + self.n :] = home
        self.buf[1] = self.n
        self.buf[_ORIGIN] = self.now
        self.buf[0] = _MAGIC

    def lock(self, exclusive: bool) -> _FileLock:
        return _FileLock(self._fd, exclusive)

    def close(self) -> None:
        if self._fd is not None:
            del self.buf
            self._mm.close()
            os.close(self._fd)
            self._fd = None

    # views
    @property
    def q_start(self) -> np.ndarray:
        return self.buf[self.HEAD : self.HEAD + self.n]

    @property
    def q_target(self) -> np.ndarray:
        return self.buf[self.HEAD + self.n :]


class _FileLock:
    def __init__(self, fd: int | None, exclusive: bool):
        self.fd, self.mode = fd, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH

    def __enter__(self) -> None:
        if self.fd is not None:
            fcntl.flock(self.fd, self.mode)

    def __exit__(self, *exc: object) -> None:
        if self.fd is not None:
            fcntl.flock(self.fd, fcntl.LOCK_UN)


# state vector slots
_MOVES, _PSTOP, _PENDING, _T0, _DUR, _SETTLE, _KEY, _RA, _RD, _W0 = 2, 3, 4, 5, 6, 7, 8, 9, 10, 11
_ORIGIN, _SIM_S = 12, 13
_KEY_BITS = 52  # a key below 2**53 is exact in a float64 slot; set_joints keys are 2**52 + move counter


def move_key(q_rad: ArrayLike) -> int:
    """The key of a commanded move: its target joints rounded to 1e-9 rad, hashed (52 bits)."""
    q = np.round(np.asarray(q_rad, dtype=float) * 1e9).astype(np.int64)
    digest = hashlib.blake2b(q.tobytes(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & ((1 << _KEY_BITS) - 1)


def arrival_key(target_key: int, arrivals_before: int) -> int:
    """The key of an arrival at a target: the target's move_key for the first, then hashed with how many
    arrivals there came before (52 bits, below the set_joints keys)."""
    if arrivals_before == 0:
        return target_key
    digest = hashlib.blake2b(np.array([target_key, arrivals_before], dtype=np.int64).tobytes(),
                             digest_size=8).digest()
    return int.from_bytes(digest, "little") & ((1 << _KEY_BITS) - 1)


class Cell:
    """The simulated cell (thread-safe; optionally shared between processes through a state file)."""

    def __init__(self, config: CellConfig | None = None, shared_state: str | Path | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.config = config or CellConfig.default()
        self._clock = clock  # seconds; time.monotonic (system-wide) whenever the state file is shared
        cfg = self.config
        self.model = RobotModel.load(cfg.model)
        n = self.model.n_joints
        self._lock = threading.RLock()
        masses = np.array(list(cfg.link_masses_kg) or [3.0] * n, dtype=float)
        masses[-1] += cfg.payload_kg
        self.arm = TrueArm.draw(
            self.model, np.random.default_rng([cfg.seed, 0]),
            joint_offset_std_rad=np.radians(cfg.joint_offset_std_deg),
            link_length_std_mm=cfg.link_length_std_mm, twist_std_rad=np.radians(cfg.twist_std_deg),
            masses_kg=masses, compliance_rad_per_nm=np.radians(cfg.compliance_deg_per_nm))
        self.true_model = self.arm.model
        home = np.radians(cfg.home_deg) if cfg.home_deg else np.zeros(n)
        if home.shape != (n,):
            raise InputError(f"home_deg has {home.size} values, the {cfg.model} has {n} joints")
        self.holders_mm = np.asarray(cfg.holders_mm, dtype=float)
        self._facing = np.asarray(cfg.smr_facing, dtype=float) / np.linalg.norm(cfg.smr_facing)
        self.Y = se3.make(rpy_matrix(np.radians(cfg.tracker_rpy_deg)), cfg.tracker_position_mm)
        self._view = TrackerView(self.Y[:3, 3], cfg.acceptance_half_angle_deg, cfg.min_range_mm,
                                 cfg.max_range_mm, cfg.link_radius_mm, cfg.los_clearance_mm)
        self._Y_inv = se3.inv(self.Y)
        self.X = plate_frame(self.holders_mm)
        self._state = _State(n, Path(shared_state) if shared_state else None, home, clock())
        self._drift_rate = np.asarray(cfg.drift_mm_per_h, dtype=float) / 3600.0  # mm per simulated s
        self._beam_blocked = False
        self._measure_move = -1
        self._n_measures: dict[int, int] = {}  # holder -> measurements since move _measure_move
        self._nest = np.asarray(cfg.nest_mm, dtype=float) if cfg.nest_mm else None
        self._nest_count = 0  # nest measurements so far (its noise draws)
        self._arrivals: dict[int, int] = {}  # target move_key -> arrivals there the arm has left

    @property
    def n_joints(self) -> int:
        return self.model.n_joints

    def close(self) -> None:
        """Release the shared state file (the file itself stays for the other process)."""
        self._state.close()

    # ---- motion -------------------------------------------------------------------------
    def command_joints(self, q_rad: ArrayLike, speed_rad_s: float, accel_rad_s2: float) -> float:
        """Start a synchronized trapezoidal joint move; return its wall-clock duration in seconds.

        Refuses (ProtectiveStop) while stopped and (MotionRejected) outside the model's joint limits.
        A move chosen by the protective-stop simulation stops halfway and leaves the arm stopped.
        """
        q = np.asarray(q_rad, dtype=float)
        if q.shape != (self.n_joints,) or not np.all(np.isfinite(q)):
            raise MotionRejected(f"target must be {self.n_joints} finite joint angles, got {q_rad!r}")
        bad = np.flatnonzero((q < self.model.lower_rad) | (q > self.model.upper_rad))
        if bad.size:
            i = int(bad[0])
            raise MotionRejected(
                f"joint {i + 1} target {np.degrees(q[i]):.3f} deg outside the {self.model.name} limits "
                f"[{np.degrees(self.model.lower_rad[i]):.1f}, {np.degrees(self.model.upper_rad[i]):.1f}] deg")
        if not (speed_rad_s > 0 and accel_rad_s2 > 0):
            raise MotionRejected(f"speed and acceleration must be > 0, got {speed_rad_s}, {accel_rad_s2}")
        cfg = self.config
        with self._lock, self._state.lock(True):
            buf = self._state.buf
            if self._pstop_locked():
                raise ProtectiveStop("robot is in protective stop: clear it before moving")
            now = self._clock()
            q_now = self._actual_locked(now)
            moves = int(buf[_MOVES]) + 1
            stop_rng = np.random.default_rng([cfg.seed, 3, moves])
            stops = (cfg.protective_stop_every and moves % cfg.protective_stop_every == 0) or (
                stop_rng.random() < cfg.protective_stop_probability)
            if stops:
                q = q_now + 0.5 * (q - q_now)
            d = float(np.abs(q - q_now).max())
            duration = _trapezoid_duration(d, speed_rad_s, accel_rad_s2)
            ramp = min(speed_rad_s / accel_rad_s2 / duration, 0.5) if duration > 0 else 0.5
            key = self._arrival_locked(q, now)  # before the state below is replaced
            self._state.q_start[:] = q_now
            self._state.q_target[:] = q
            buf[_MOVES] = moves
            buf[_KEY] = float(key)
            buf[_PENDING] = 1.0 if stops else 0.0
            buf[_T0] = now
            buf[_DUR] = duration * cfg.time_scale
            buf[_SETTLE] = cfg.settle_s * cfg.time_scale
            buf[_SIM_S] += duration + cfg.settle_s
            buf[_RA] = buf[_RD] = ramp
            buf[_W0] = 0.0
            return float(buf[_DUR])

    def _arrival_locked(self, q: np.ndarray, now: float) -> int:
        """The repeatability key of a move to q: the current one when q is where the arm is or is heading
        (no new arrival); else a new arrival, after counting the one the arm leaves (if it got there)."""
        buf = self._state.buf
        target = move_key(q)
        here = move_key(self._state.q_target)
        key = int(buf[_KEY])
        commanded = buf[_MOVES] > 0 and key < (1 << _KEY_BITS)  # the arm is where a command took it
        if commanded and here == target:
            return key  # re-commanded (a resume): the same landing
        if commanded and now >= buf[_T0] + buf[_DUR]:
            self._arrivals[here] = self._arrivals.get(here, 0) + 1  # arrived there (or stopped there)
        return arrival_key(target, self._arrivals.get(target, 0))

    def set_joints(self, q_rad: ArrayLike) -> None:
        """Put the arm at q instantly (tests, initial state); counts as a move for repeatability noise."""
        q = np.asarray(q_rad, dtype=float)
        if q.shape != (self.n_joints,):
            raise ValueError(f"set_joints needs {self.n_joints} joints, got shape {q.shape}")
        with self._lock, self._state.lock(True):
            buf = self._state.buf
            self._state.q_start[:] = q
            self._state.q_target[:] = q
            buf[_MOVES] += 1
            buf[_KEY] = float((1 << _KEY_BITS) + int(buf[_MOVES]))
            buf[_PENDING] = 0.0
            buf[_T0] = self._clock()
            buf[_DUR] = 0.0
            buf[_SETTLE] = 0.0

    def halt(self, decel_rad_s2: float | None = None) -> float:
        """Stop the current motion (a normal stop, not a protective one); the wall seconds until at rest.

        decel None: where the arm is now. Otherwise it decelerates along its path at decel_rad_s2 (on the
        joint moving fastest), as a controller's program stop or stopj(a) does; a move already braking
        harder than that keeps its own profile down to its target."""
        with self._lock, self._state.lock(True):
            if decel_rad_s2 is None:
                self._freeze_locked()
                return 0.0
            if not decel_rad_s2 > 0:
                raise MotionRejected(f"deceleration must be > 0, got {decel_rad_s2}")
            return self._brake_locked(self._clock(), float(decel_rad_s2))

    def actual_joints(self) -> np.ndarray:
        """Encoder joints (n,) in rad, interpolated along the motion when time_scale > 0."""
        with self._lock, self._state.lock(False):
            return self._actual_locked(self._clock())

    def motion_state(self) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """(t, q, qd, qdd) at one instant t of the clock: joints (rad) and their exact time derivatives
        (rad/s, rad/s^2 of wall time) along the simulated profile."""
        with self._lock, self._state.lock(False):
            now = self._clock()
            return (now, *self._motion_locked(now))

    def motion_and_stop(self) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, bool]:
        """motion_state and whether the arm is in protective stop, read at one instant: read apart, a
        stop landing between the two reads gives a frame that says "stopped" with the arm still moving."""
        with self._lock, self._state.lock(False):
            now = self._clock()
            return (now, *self._motion_locked(now), self._pstop_locked())

    def target_joints(self) -> np.ndarray:
        """The joints of the current (or last) motion's end."""
        with self._lock, self._state.lock(False):
            return self._state.q_target.copy()

    @property
    def move_count(self) -> int:
        with self._lock, self._state.lock(False):
            return int(self._state.buf[_MOVES])

    def is_moving(self) -> bool:
        with self._lock, self._state.lock(False):
            buf = self._state.buf
            return bool(self._clock() < buf[_T0] + buf[_DUR])

    def wait_for_move(self, count: int, timeout_s: float = 30.0) -> bool:
        """Poll (across processes too) until the move counter reaches count; False on timeout."""
        deadline = time.monotonic() + timeout_s
        while self.move_count < count:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.002)
        return True

    def wait_until_settled(self, timeout_s: float = 60.0) -> bool:
        """Sleep until the motion has ended and settled; False on timeout."""
        deadline = self._clock() + timeout_s
        while True:
            with self._lock, self._state.lock(False):
                buf = self._state.buf
                t_settled = buf[_T0] + buf[_DUR] + buf[_SETTLE]
            now = self._clock()
            if now >= t_settled:
                return True
            if now >= deadline:
                return False
            time.sleep(min(t_settled - now, deadline - now, 0.05))

    # ---- protective stop ----------------------------------------------------------------
    def trigger_protective_stop(self) -> None:
        with self._lock, self._state.lock(True):
            self._freeze_locked()
            self._state.buf[_PSTOP] = 1.0

    def clear_protective_stop(self) -> None:
        with self._lock, self._state.lock(True):
            if self._pstop_locked():
                self._freeze_locked()
            self._state.buf[_PSTOP] = 0.0
            self._state.buf[_PENDING] = 0.0

    @property
    def in_protective_stop(self) -> bool:
        with self._lock, self._state.lock(False):
            return self._pstop_locked()

    def _pstop_locked(self) -> bool:
        buf = self._state.buf
        return bool(buf[_PSTOP]) or (bool(buf[_PENDING]) and self._clock() >= buf[_T0] + buf[_DUR])

    def _freeze_locked(self) -> None:
        buf = self._state.buf
        now = self._clock()
        q = self._actual_locked(now)
        if buf[_PENDING] and now >= buf[_T0] + buf[_DUR]:
            buf[_PSTOP] = 1.0
        self._state.q_start[:] = q
        self._state.q_target[:] = q
        buf[_PENDING] = 0.0
        buf[_T0], buf[_DUR] = now, 0.0

    def _brake_locked(self, now: float, decel: float) -> float:
        """Replace the motion by a constant deceleration from its current speed to rest along its path."""
        buf = self._state.buf
        dur, t0 = float(buf[_DUR]), float(buf[_T0])
        if dur <= 0 or now >= t0 + dur:
            return 0.0  # at rest already
        s, w, _ = _profile((now - t0) / dur, buf[_RA], buf[_RD], buf[_W0])
        qs, qt = self._state.q_start.copy(), self._state.q_target.copy()
        speed = float(np.abs(qt - qs).max()) * w / dur  # the fastest joint, rad per wall second
        # the deceleration is in simulated time; time_scale > 0 here, as the arm moves
        t_stop = speed * self.config.time_scale**2 / decel
        ds = (w / dur) * t_stop / 2.0  # path fraction covered while braking
        if t_stop <= 0 or s + ds >= 1.0:
            return t0 + dur - now  # at rest already, or braking harder than decel: its own end
        self._state.q_start[:] = qs + s * (qt - qs)
        self._state.q_target[:] = qs + (s + ds) * (qt - qs)
        buf[_PENDING] = 0.0  # the move chosen to end in a protective stop no longer reaches its end
        buf[_T0], buf[_DUR] = now, t_stop
        buf[_RA], buf[_RD], buf[_W0] = 0.0, 1.0, 2.0  # all deceleration, from the current speed
        return t_stop

    def _actual_locked(self, now: float) -> np.ndarray:
        return self._motion_locked(now)[0]

    def _motion_locked(self, now: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, qd, qdd) at time now: position along the profile and its exact derivatives."""
        buf = self._state.buf
        qs, qt = self._state.q_start.copy(), self._state.q_target.copy()
        dur = float(buf[_DUR])
        if dur <= 0 or now >= buf[_T0] + dur:
            return qt, np.zeros_like(qt), np.zeros_like(qt)
        s, w, dw = _profile(max(now - buf[_T0], 0.0) / dur, buf[_RA], buf[_RD], buf[_W0])
        return qs + s * (qt - qs), (qt - qs) * (w / dur), (qt - qs) * (dw / dur**2)

    # ---- physics ------------------------------------------------------------------------
    def deflection(self, q_rad: ArrayLike) -> np.ndarray:
        """Gravity deflection of each joint (..., n) rad (calib.true_arm, the one arm physics)."""
        return self.arm.deflection(q_rad)

    def true_flange(self, q_rad: ArrayLike) -> np.ndarray:
        """True flange poses (..., 4, 4) for encoder joints q: hidden errors and compliance."""
        return self.arm.flange(q_rad)

    def _repeat_offset(self, key: int) -> np.ndarray:
        """The per-move flange displacement: RP = mean + 3 std of |d| gives sigma ~ RP / 3.6 per axis."""
        sigma = self.config.repeatability_mm / 3.6
        rng = np.random.default_rng([self.config.seed, 1, key])
        d = rng.normal(0.0, sigma, 3)
        w = rng.normal(0.0, sigma / 500.0, 3)  # the same displacement over a ~0.5 m lever
        return se3.from_rotvec(w, d)

    def _snapshot(self) -> tuple[np.ndarray, int, int, bool]:
        """(joints now, key of the current move, move counter, settled)."""
        with self._lock, self._state.lock(False):
            now = self._clock()
            buf = self._state.buf
            return (self._actual_locked(now), int(buf[_KEY]), int(buf[_MOVES]),
                    now >= buf[_T0] + buf[_DUR] + buf[_SETTLE])

    def _smr_now(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        q, key, _, _ = self._snapshot()
        T = self.true_flange(q) @ self._repeat_offset(key)
        return q, T, se3.apply(self._Y_inv, se3.apply(T, self.holders_mm)), self.deflection(q)

    def smr_visible(self, q_rad: ArrayLike) -> np.ndarray:
        """(..., 3) bool: each SMR faces the tracker within the acceptance angle, in range, beam unblocked.

        Deterministic (no repeatability, no random beam breaks): for planners choosing poses.
        """
        q = np.asarray(q_rad, dtype=float)
        return self._beam_states(q, self.true_flange(q)) == 0

    def _beam_states(self, q: np.ndarray, T_flange: np.ndarray) -> np.ndarray:
        """(..., 3) codes: 0 ok, 1 faces away / blocked, 2 out of range (calib.visibility on the true arm,
        the same geometry the planner checks on the nominal one)."""
        frames, _ = self.arm.joint_frames(q)
        smr = se3.apply(T_flange[..., None, :, :], self.holders_mm)  # (..., 3, 3) base frame
        facing = np.einsum("...ij,j->...i", T_flange[..., :3, :3], self._facing)
        return beam_report(self._view, smr, facing, frames[..., :3, 3]).code

    def set_beam_blocked(self, blocked: bool) -> None:
        """Test hook: an obstacle in the beam (every holder reads BEAM_BROKEN until cleared)."""
        with self._lock:
            self._beam_blocked = bool(blocked)

    # ---- tracker ------------------------------------------------------------------------
    def sim_time_s(self) -> float:
        """Simulated seconds since the (shared) state was made: wall time / time_scale, or with time_scale
        0 (instant motion) the simulated durations of every move and settle so far."""
        with self._lock, self._state.lock(False):
            buf = self._state.buf
            if self.config.time_scale > 0:
                return max(0.0, (self._clock() - float(buf[_ORIGIN])) / self.config.time_scale)
            return float(buf[_SIM_S])

    def drift_mm(self) -> np.ndarray:
        """The tracker's drift now (3,) mm in its frame: drift_mm_per_h x the simulated time."""
        if not np.any(self._drift_rate):
            return np.zeros(3)
        return self._drift_rate * self.sim_time_s()

    def measure(
        self, holder: int, n_samples: int, rng: np.random.Generator | None = None
    ) -> tuple[np.ndarray, TrackerState]:
        """The tracker's view of the SMR in `holder` (1..3): samples (n_samples, 3) mm in the tracker frame.

        The state is NOT_LOCKED until the arm has settled, BEAM_BROKEN when the SMR faces away, the line of
        sight is blocked or a random beam break happens, OUT_OF_RANGE beyond the range; samples are then
        empty. The per-measurement error (point noise, ppm) is shared by the samples; sample noise is not.
        """
        if holder not in (1, 2, 3):
            raise ValueError(f"holder must be 1, 2 or 3, got {holder!r}")
        if n_samples < 1:
            raise ValueError(f"n_samples must be >= 1, got {n_samples!r}")
        cfg = self.config
        q, key, moves, settled = self._snapshot()
        empty = np.empty((0, 3))
        if not settled:
            return empty, TrackerState.NOT_LOCKED
        with self._lock:
            if self._measure_move != moves:  # a new move (even to where the arm is): counts start again
                self._measure_move, self._n_measures = moves, {}
            k = self._n_measures.get(holder, 0)
            if rng is None:  # a caller's own rng (a status probe) does not use up a rank
                self._n_measures[holder] = k + 1
            blocked_by_hook = self._beam_blocked
        rng = rng or np.random.default_rng([cfg.seed, 2, key, holder, k])
        T = self.true_flange(q) @ self._repeat_offset(key)
        code = int(self._beam_states(q, T)[holder - 1])
        if code == 2:
            return empty, TrackerState.OUT_OF_RANGE
        if code == 1 or blocked_by_hook or rng.random() < cfg.beam_break_probability:
            return empty, TrackerState.BEAM_BROKEN
        p = se3.apply(self._Y_inv, se3.apply(T, self.holders_mm[holder - 1]))
        r = np.linalg.norm(p)
        bias = rng.normal(0.0, cfg.point_noise_mm, 3) + (p / r) * rng.normal(0.0, cfg.ppm * 1e-6 * r)
        samples = p + bias + self.drift_mm() + rng.normal(0.0, cfg.sample_noise_mm, (n_samples, 3))
        return samples, TrackerState.OK

    def reflectors_mm(self) -> dict[int, np.ndarray]:
        """Where each reflector is now (true, tracker frame, mm): holders 1..3 and the nest (NEST) if any."""
        _, _, smr, _ = self._smr_now()
        out = {h: smr[h - 1] for h in (1, 2, 3)}
        if self._nest is not None:
            out[NEST] = self._nest.copy()
        return out

    def locate(self, aim_mm: ArrayLike, radius_mm: float) -> int | None:
        """The reflector a tracker pointed at aim_mm (tracker frame) finds searching within radius_mm: the
        nearest one there (a holder 1..3 or NEST), None when none is (the tracker's "reflector not found")."""
        aim = np.asarray(aim_mm, dtype=float)
        found = [(float(np.linalg.norm(p - aim)), k) for k, p in self.reflectors_mm().items()]
        near = [(d, k) for d, k in found if d <= radius_mm]
        return min(near)[1] if near else None

    def measure_nest(self, n_samples: int, rng: np.random.Generator | None = None
                     ) -> tuple[np.ndarray, TrackerState]:
        """The nest SMR (samples (n, 3) mm, tracker frame) with the tracker's noise and drift; the arm does
        not matter. NOT_LOCKED (no samples) when the cell has no nest."""
        if self._nest is None:
            return np.empty((0, 3)), TrackerState.NOT_LOCKED
        cfg = self.config
        with self._lock:
            k = self._nest_count
            if rng is None:
                self._nest_count += 1
        rng = rng or np.random.default_rng([cfg.seed, 7, k])
        p = self._nest
        r = float(np.linalg.norm(p))
        bias = rng.normal(0.0, cfg.point_noise_mm, 3) + (p / r) * rng.normal(0.0, cfg.ppm * 1e-6 * r)
        return p + bias + self.drift_mm() + rng.normal(0.0, cfg.sample_noise_mm, (n_samples, 3)), \
            TrackerState.OK

    # ---- truth --------------------------------------------------------------------------
    def truth(self) -> CellTruth:
        q, T, smr, dq = self._smr_now()
        return CellTruth(
            X=self.X.copy(), Y=self.Y.copy(), true_model=self.true_model, holders_mm=self.holders_mm.copy(),
            smr_true_mm=smr, flange_true=T, q_rad=q, deflection_rad=dq,
            joint_offsets_rad=self.arm.joint_offsets_rad.copy(),
            placement_errors=self.arm.placement_errors.copy(),
        )


def _trapezoid_duration(d: float, v: float, a: float) -> float:
    """Time to travel d with a symmetric trapezoidal (or triangular) velocity profile (calib.motion)."""
    return float(trapezoid_time_s(d, v, a))


def _profile(x: float, ra: float, rd: float, w0: float) -> tuple[float, float, float]:
    """(s, ds/dx, d2s/dx2): path fraction s at normalized time x in [0, 1] of a piecewise-linear speed
    profile that starts at w0 (normalized: path per duration), ramps to a cruise speed over the fraction ra
    of the duration and down to 0 over the last fraction rd (rd > 0); the cruise speed makes s(1) = 1.

    A move from rest has w0 = 0, ra = rd (0.5: triangular); a brake to rest has ra = 0, rd = 1, w0 = 2."""
    x = min(max(x, 0.0), 1.0)
    wc = (1.0 - w0 * ra / 2.0) / (1.0 - ra / 2.0 - rd / 2.0)
    if x < ra:
        return w0 * x + (wc - w0) * x * x / (2.0 * ra), w0 + (wc - w0) * x / ra, (wc - w0) / ra
    if x < 1.0 - rd:
        return (w0 + wc) * ra / 2.0 + wc * (x - ra), wc, 0.0
    y = 1.0 - x
    return 1.0 - wc * y * y / (2.0 * rd), wc * y / rd, -wc / rd
