"""An emScon TPI server emulator on loopback TCP, measuring the simulated cell (docs/tpi-protocol.md).

TpiEmulator is the transport-free core: one command packet in, a Reply (packets, delay, fault actions)
out. TpiServer serves it on HOST:PORT (127.0.0.0/8 only), one client at a time as the tracker does: a
second connection gets an ES_RS_MultiConnectionsNotAllowed error packet and is closed. When a client
goes away (or is dropped) the next one is served.

Physics come from drivers.sim.cell.Cell, shared with `localcal sim ur` through --state FILE, so a separate
process measures what the UR simulator moved to:
- 3D, aimed (a client that sends GoPosition): GoPosition points the beam at a point (tracker frame, mm);
  FindReflector then locks onto the nearest reflector within the search radius (SetSearchParams; 5 mm
  until set) of that point, a plate SMR or the cell's nest SMR (Cell.locate), if its beam is clear; none
  there is "reflector not found" (FindReflector answered ES_RS_MeasurementStatusNotReady, ReflectorFound
  clear) and StartMeasurement fails until a search succeeds. The nest is measured with the tracker's
  noise and drift (Cell.measure_nest). A StartMeasurement with no GoPosition since the previous one is
  not aimed (below): someone else put the beam on an SMR.
- 3D, not aimed: TPI has no notion of holders, so the emulator stands in for the operator who puts the
  beam on the SMR the campaign measures next: after every arm move it is on holder 1, and it goes on to the
  next holder after each successful measurement (1, 2, 3, then 1 again); a failed one stays on its SMR.
  StartMeasurement averages round(lMeasTime x 200 Hz) samples of Cell.measure: the result is their mean
  and per-sample std, as FakeTracker gives.
- 6DoF: a probe whose frame is the plate's end-effector frame (Cell.X): pose = Y^-1 T_flange X, from the
  true flange (hidden errors, compliance, repeatability), seen when the plate's holder-1 SMR is; noise
  per result: point_noise + sample_noise / sqrt(samples) on the position, angle_noise_deg on the rotation,
  and the cell's tracker drift (Cell.drift_mm) on the position, as on every 3D point.
- the weather: 20 C, 1013.25 mbar, 50 %RH until SetEnvironmentParams changes it.

Faults (`--faults`, parse_faults): KIND@N acts on the N-th StartMeasurement (0-based, counted over the
emulator's life), except lost@N, which acts on the N-th GoPosition: the search after it finds nothing (the
SMR is not where it was aimed: knocked off its holder, or a wrong prediction); `split` alone splits every
packet sent. Kinds: beam (beam broken: an error packet
instead of the result), error (the command answered ES_RS_CommunicationWithSensorFailed), stall (never
answered), drop (the connection closed instead of answering), garbage (non-TPI bytes before the answer),
split (every packet of the answer sent in pieces, 15 ms apart).
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import math
import select
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from calib import se3
from calib.errors import InputError
from drivers.base import TrackerState
from drivers.sim.cell import NEST, Cell, move_key
from drivers.tpi import wire
from drivers.tpi.wire import (
    Cmd,
    CommandAnswer,
    CommandPacket,
    ErrorPacket,
    ProbeStationaryResult,
    SingleMeasResult,
    Status,
    StatusChange,
)

FAULT_KINDS = ("beam", "error", "stall", "drop", "garbage", "split", "lost")
GARBAGE = b"\xff\xff\xff\xffHTTP/1.1 400 not a tracker\r\n"  # size field -1: never a packet start
REFLECTORS = {1: (5, "RRR 1.5in", 0.0), 2: (6, "RRR 0.5in", 0.0), 3: (1, "CCR 7/8in", 0.0)}
SSC_UNITS, SSC_COORDINATES, SSC_MODE, SSC_REFLECTOR, SSC_ENVIRONMENT = 6, 12, 17, 7, 2
SAMPLE_RATE_HZ = 200.0
Handler = Callable[["TpiEmulator", tuple[Any, ...]], tuple[Any, ...]]  # (status, values, events)
log = logging.getLogger("localcal.tpi_emulator")


def check_loopback(host: str) -> str:
    """The host as an IPv4 literal inside 127.0.0.0/8; anything else is refused (this is a simulator)."""
    host = "127.0.0.1" if host == "localhost" else host
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        raise InputError(f"--host {host}: the TPI emulator binds to 127.0.0.0/8 only ('{host}' is not an IP "
                         "address)") from None
    if addr not in ipaddress.ip_network("127.0.0.0/8"):
        raise InputError(f"--host {host}: the TPI emulator binds to 127.0.0.0/8 only ({host} is not "
                         "loopback)")
    return str(addr)


@dataclass
class TpiFaults:
    """at: {StartMeasurement number (0-based, emulator life): fault kind}; split_all splits every packet;
    lost: the GoPosition numbers after which the search finds nothing."""

    at: dict[int, str] = field(default_factory=dict)
    split_all: bool = False
    lost: set[int] = field(default_factory=set)  # GoPosition numbers whose search finds nothing


def parse_faults(items: list[str]) -> TpiFaults:
    """'beam@2', 'stall@5', 'split' ... (items may hold several, comma-separated) -> TpiFaults."""
    faults = TpiFaults()
    for item in (part.strip() for text in items for part in text.split(",")):
        if not item:
            continue
        kind, at, n = item.partition("@")
        if kind not in FAULT_KINDS:
            raise InputError(f"--faults {item}: unknown fault '{kind}' (known: {', '.join(FAULT_KINDS)})")
        if not at:
            if kind != "split":
                raise InputError(f"--faults {item}: say which measurement, e.g. {kind}@3 (only split applies "
                                 "to every packet)")
            faults.split_all = True
            continue
        if not n.isdigit():
            raise InputError(f"--faults {item}: N in {kind}@N must be a measurement number 0, 1, 2, ...")
        if kind == "lost":
            faults.lost.add(int(n))
        else:
            faults.at[int(n)] = kind
    return faults


@dataclass
class Reply:
    packets: list[bytes] = field(default_factory=list)
    delay_s: float = 0.0
    stall: bool = False
    drop: bool = False
    garbage: bool = False
    split: bool = False


class TpiEmulator:
    """The emScon server's side of the protocol on a Cell, with faults. Not thread-safe: one client."""

    def __init__(self, cell: Cell, faults: TpiFaults | None = None, init_s: float = 0.2,
                 angle_noise_deg: float = 0.002, initialized: bool = False) -> None:
        self.cell = cell
        self.faults = faults or TpiFaults()
        self.init_s = init_s
        self.angle_noise_deg = angle_noise_deg
        self.initialized = initialized
        self.weather = (20.0, 1013.25, 50.0)
        self.units = (wire.LENGTH_MM, wire.ANGLE_DEG, wire.TEMPERATURE_C, wire.PRESSURE_MBAR,
                      wire.HUMIDITY_RH)
        self.mode = wire.MODE_STATIONARY
        self.reflector = 1
        self.meas_ms = 1000
        self.measurements = 0  # StartMeasurement commands received (fault numbering)
        self._pose_moves = -1
        self._done: set[int] = set()  # holders measured since the arm's last move
        self._probe_count = 0
        self.search_radius_mm = 5.0  # SetSearchParams changes it (*assumed* default: the header gives none)
        self.aims = 0  # GoPosition commands received (lost@N numbering)
        self._aim: np.ndarray | None = None  # where the beam was last pointed; None: never (not aimed)
        self._locked: int | None = None  # the reflector the last search locked onto (holder 1..3 or NEST)
        self._lost = False  # the search after this aim finds nothing (lost@N)
        self._aimed = False  # a GoPosition came since the last StartMeasurement: measure what it found
        serial = "".join(c for c in cell.config.identity.split(",")[-1] if c.isdigit())
        self.serial = int(serial or 1)

    # ---- state -----------------------------------------------------------------------------------------
    def _holder(self) -> int:
        """The SMR the beam is on: holder 1 after a move, then the next one after each success."""
        moves = self.cell.move_count
        if moves != self._pose_moves:
            self._pose_moves, self._done = moves, set()
        left = [h for h in (1, 2, 3) if h not in self._done]
        if not left:
            self._done = set()
            left = [1, 2, 3]
        return left[0]

    def _beam_state(self) -> TrackerState:
        """Is the beam locked now (a probe: uses up no measurement rank)?"""
        if self._aimed:
            return self._state_of(self._locked)
        return self.cell.measure(self._holder(), 1, rng=np.random.default_rng(0))[1]

    def _state_of(self, reflector: int | None) -> TrackerState:
        """The beam's state on one reflector (None: not locked on any)."""
        if reflector is None:
            return TrackerState.NOT_LOCKED
        if reflector == NEST:
            return self.cell.measure_nest(1, rng=np.random.default_rng(0))[1]
        return self.cell.measure(reflector, 1, rng=np.random.default_rng(0))[1]

    # ---- the core --------------------------------------------------------------------------------------
    def handle(self, packet: wire.Packet) -> Reply:
        if not isinstance(packet, CommandPacket):
            return Reply()
        cmd = packet.command
        if cmd == Cmd.START_MEASUREMENT:
            return self._start()
        if cmd == Cmd.GET_REFLECTORS:
            return Reply(self.reflector_answers(), split=self.faults.split_all)
        handler = self._HANDLERS.get(cmd)
        if handler is None:
            return Reply([wire.encode(CommandAnswer(cmd, Status.NOT_IMPLEMENTED))])
        status, values, events = handler(self, packet.args)
        out = [wire.encode(CommandAnswer(cmd, status, values if status == Status.ALL_OK else ()))]
        out += [wire.encode(StatusChange(e)) for e in (events if status == Status.ALL_OK else ())]
        delay = self.init_s if cmd == Cmd.INITIALIZE else 0.0
        return Reply(out, delay_s=delay, split=self.faults.split_all)

    def _on_system_status(self, _args: tuple) -> tuple:
        tps = wire.TPS_INITIALIZED if self.initialized else 3  # ES_TPS_Booted
        return Status.ALL_OK, (0, tps, 3, 2, 3, 6, 0, 1, 0, self.serial), ()

    def _on_status_info(self, _args: tuple) -> tuple:
        flags = 1 | 2 | 4 | 8 | 4096  # tracker, its compensation, ADM, its compensation, face 1
        if self._beam_state() is TrackerState.OK:
            flags |= wire.MSI_REFLECTOR_FOUND
        if self.initialized:
            flags |= wire.MSI_INITIALIZED
        return Status.ALL_OK, (0, flags), ()

    def _on_tracker_status(self, _args: tuple) -> tuple:
        ready = self.initialized and self._beam_state() is TrackerState.OK
        return Status.ALL_OK, (wire.TS_READY if ready else wire.TS_NOT_READY,), ()

    def _on_initialize(self, _args: tuple) -> tuple:
        self.initialized = True
        return Status.ALL_OK, (), ()

    def _on_units(self, args: tuple) -> tuple:
        if tuple(args) != self.units:  # the emulator speaks mm, deg, C, mbar, %RH only
            return Status.NOT_IMPLEMENTED, (), ()
        return Status.ALL_OK, (), (SSC_UNITS,)

    def _on_coordinates(self, args: tuple) -> tuple:
        return (Status.ALL_OK, (), (SSC_COORDINATES,)) if args[0] == wire.COORDINATES_RHR \
            else (Status.NOT_IMPLEMENTED, (), ())

    def _on_mode(self, args: tuple) -> tuple:
        if args[0] not in (wire.MODE_STATIONARY, wire.MODE_6D_STATIONARY):
            return Status.NOT_IMPLEMENTED, (), ()
        self.mode = args[0]
        return Status.ALL_OK, (), (SSC_MODE,)

    def _on_stationary(self, args: tuple) -> tuple:
        ms, _use_adm = args
        if not 1 <= ms <= 3_600_000:
            return Status.WRONG_PARAMETER1, (), ()
        self.meas_ms = ms
        return Status.ALL_OK, (), ()

    def _on_set_reflector(self, args: tuple) -> tuple:
        if args[0] not in REFLECTORS:
            return Status.WRONG_PARAMETER1, (), ()
        self.reflector = args[0]
        return Status.ALL_OK, (), (SSC_REFLECTOR,)

    def _on_get_reflector(self, _args: tuple) -> tuple:
        return Status.ALL_OK, (self.reflector,), ()

    def _on_set_environment(self, args: tuple) -> tuple:
        t, p, h = args
        if not (-40 <= t <= 80 and 300 <= p <= 1200 and 0 <= h <= 100):
            return Status.METEO_DATA_OUT_OF_RANGE, (), ()
        self.weather = (float(t), float(p), float(h))
        return Status.ALL_OK, (), (SSC_ENVIRONMENT,)

    def _on_get_environment(self, _args: tuple) -> tuple:
        return Status.ALL_OK, self.weather, ()

    def _on_find_reflector(self, _args: tuple) -> tuple:
        if self._aimed and self._aim is not None:  # search about where the beam was pointed
            self.cell.wait_until_settled(30.0)
            found = None if self._lost else self.cell.locate(self._aim, self.search_radius_mm)
            self._locked = found if self._state_of(found) is TrackerState.OK else None
            got = "nothing" if self._locked is None else f"reflector {self._locked}"
            log.info("FindReflector about %s within %g mm: %s", np.round(self._aim, 1).tolist(),
                     self.search_radius_mm, got)
        ok = self._beam_state() is TrackerState.OK
        return (Status.ALL_OK if ok else Status.MEASUREMENT_STATUS_NOT_READY), (), ()

    def _on_search_params(self, args: tuple) -> tuple:
        radius, timeout_ms = args
        if not (radius > 0 and math.isfinite(radius)) or timeout_ms < 0:
            return Status.WRONG_PARAMETER1, (), ()
        self.search_radius_mm = float(radius)
        return Status.ALL_OK, (), ()

    def _on_go_position(self, args: tuple) -> tuple:
        point = np.array(args[:3], dtype=float)
        if not np.all(np.isfinite(point)):
            return Status.WRONG_PARAMETER1, (), ()
        self._aim, self._locked, self._aimed = point, None, True  # the beam leaves the one it was on
        self._lost = self.aims in self.faults.lost
        self.aims += 1
        return Status.ALL_OK, (), ()

    def _on_birdbath(self, _args: tuple) -> tuple:
        return Status.ALL_OK, (), ()

    _HANDLERS: ClassVar[dict[int, Handler]] = {
        Cmd.GET_SYSTEM_STATUS: _on_system_status, Cmd.GET_MEASUREMENT_STATUS_INFO: _on_status_info,
        Cmd.GET_TRACKER_STATUS: _on_tracker_status, Cmd.INITIALIZE: _on_initialize, Cmd.SET_UNITS: _on_units,
        Cmd.SET_COORDINATE_SYSTEM_TYPE: _on_coordinates, Cmd.SET_MEASUREMENT_MODE: _on_mode,
        Cmd.SET_STATIONARY_MODE_PARAMS: _on_stationary, Cmd.SET_REFLECTOR: _on_set_reflector,
        Cmd.GET_REFLECTOR: _on_get_reflector, Cmd.SET_ENVIRONMENT_PARAMS: _on_set_environment,
        Cmd.GET_ENVIRONMENT_PARAMS: _on_get_environment, Cmd.FIND_REFLECTOR: _on_find_reflector,
        Cmd.GO_BIRD_BATH: _on_birdbath, Cmd.SET_SEARCH_PARAMS: _on_search_params,
        Cmd.GO_POSITION: _on_go_position,
    }

    def reflector_answers(self) -> list[bytes]:
        """GetReflectors: one answer per reflector, each with the total."""
        return [wire.encode(CommandAnswer(Cmd.GET_REFLECTORS, Status.ALL_OK,
                                          (len(REFLECTORS), i, tt, off, wire.name_field(name))))
                for i, (tt, name, off) in REFLECTORS.items()]

    # ---- measurement -----------------------------------------------------------------------------------
    def _start(self) -> Reply:
        n = self.measurements
        self.measurements += 1
        kind = self.faults.at.get(n)
        split = self.faults.split_all or kind == "split"
        if kind == "stall":
            return Reply(stall=True)
        if kind == "drop":
            return Reply(drop=True)
        cmd = Cmd.START_MEASUREMENT
        if kind == "error":
            failed = CommandAnswer(cmd, Status.COMMUNICATION_WITH_SENSOR_FAILED)
            return Reply([wire.encode(failed)], split=split)
        if not self.initialized:
            return Reply([wire.encode(CommandAnswer(cmd, Status.TRACKER_NOT_INITIALIZED))], split=split)
        delay = self.meas_ms / 1000.0 * self.cell.config.time_scale
        k = max(1, round(self.meas_ms * SAMPLE_RATE_HZ / 1000.0))
        result: SingleMeasResult | ProbeStationaryResult | None
        if kind == "beam":
            result, state = None, TrackerState.BEAM_BROKEN
        elif self.mode == wire.MODE_6D_STATIONARY:
            result, state = self._probe_result(k)
        else:
            result, state = self._smr_result(k)
        out: list[wire.Packet]
        if result is not None and state is TrackerState.OK:
            out = [CommandAnswer(cmd, Status.ALL_OK), result]
        elif state in (TrackerState.NOT_LOCKED, TrackerState.OK):
            out = [CommandAnswer(cmd, Status.NO_STATIONARY_RESULT)]
        else:  # beam broken, blocked or out of range: the unsolicited error
            out = [CommandAnswer(cmd, Status.ALL_OK), StatusChange(wire.SSC_MEAS_NOT_READY),
                   ErrorPacket(cmd, Status.MEASUREMENT_STATUS_NOT_READY)]
        log.info("StartMeasurement %d: %s", n, state.value)
        return Reply([wire.encode(p) for p in out], delay_s=delay, garbage=kind == "garbage", split=split)

    def _smr_result(self, k: int) -> tuple[SingleMeasResult | None, TrackerState]:
        h = self._locked if self._aimed else self._holder()
        self._aimed = False
        if h is None:
            return None, TrackerState.NOT_LOCKED
        samples, state = self.cell.measure_nest(k) if h == NEST else self.cell.measure(h, k)
        if state is not TrackerState.OK:
            return None, state
        self._done.add(h)
        mean = samples.mean(axis=0)
        std = samples.std(axis=0, ddof=1) if k > 1 else np.zeros(3)
        t, p, hum = self.weather
        return SingleMeasResult(
            Status.ALL_OK, wire.MODE_STATIONARY, 0, tuple(mean), tuple(std), float(np.linalg.norm(std)),
            (0.0, 0.0, 0.0), tuple(std), float(np.linalg.norm(std)), t, p, hum), state

    def _probe_result(self, k: int) -> tuple[ProbeStationaryResult | None, TrackerState]:
        state = self.cell.measure(1, 1, rng=np.random.default_rng(1))[1]
        if state is not TrackerState.OK:
            return None, state
        cfg = self.cell.config
        moves = self.cell.move_count
        if moves != self._pose_moves:
            self._pose_moves, self._done, self._probe_count = moves, set(), 0
        rng = np.random.default_rng([cfg.seed, 61, move_key(self.cell.target_joints()), self._probe_count])
        self._probe_count += 1
        truth = self.cell.truth()
        pose = se3.inv(truth.Y) @ truth.flange_true @ truth.X
        noise = math.hypot(cfg.point_noise_mm, cfg.sample_noise_mm / math.sqrt(k))
        position = pose[:3, 3] + rng.normal(0.0, noise, 3) + self.cell.drift_mm()
        R = pose[:3, :3] @ se3.exp_so3(rng.normal(0.0, np.radians(self.angle_noise_deg), 3))
        sp = (cfg.sample_noise_mm,) * 3
        sr = (self.angle_noise_deg,) * 3
        t, p, hum = self.weather
        zero3 = (0.0, 0.0, 0.0)
        return ProbeStationaryResult(
            Status.ALL_OK, wire.MODE_6D_STATIONARY, 0, 0, wire.ROT_STATUS_VALID, 1, 0, 0, 0, 0,
            position=tuple(position), std_position=sp, std_position_total=float(np.linalg.norm(sp)),
            covar_position=zero3, apriori_std_position=sp,
            apriori_std_position_total=float(np.linalg.norm(sp)),
            apriori_covar_position=zero3, quaternion=tuple(matrix_quaternion(R)),
            rotation_angles=tuple(np.degrees(zyx_angles(R))), std_rotation=sr,
            std_rotation_total=float(np.linalg.norm(sr)), covar_rotation=zero3, apriori_std_rotation=sr,
            apriori_std_rotation_total=float(np.linalg.norm(sr)), apriori_covar_rotation=zero3,
            temperature=t, pressure=p, humidity=hum), state


def matrix_quaternion(R: np.ndarray) -> np.ndarray:
    """(q0, q1, q2, q3), q0 >= 0 the scalar part, of a rotation matrix (the inverse of the client's)."""
    m = np.asarray(R, dtype=float)
    tr = np.trace(m)
    cands = np.array([1 + tr, 1 + m[0, 0] - m[1, 1] - m[2, 2], 1 - m[0, 0] + m[1, 1] - m[2, 2],
                      1 - m[0, 0] - m[1, 1] + m[2, 2]])
    i = int(np.argmax(cands))
    s = 2.0 * math.sqrt(cands[i])
    if i == 0:
        v = [s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif i == 1:
        v = [(m[2, 1] - m[1, 2]) / s, s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif i == 2:
        v = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s]
    else:
        v = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4]
    q = np.array(v)
    return -q if q[0] < 0 else q


def zyx_angles(R: np.ndarray) -> np.ndarray:
    """(rx, ry, rz) rad with R = Rz(rz) Ry(ry) Rx(rx): the emulator's choice for the RotationAngle fields."""
    return np.array([math.atan2(R[2, 1], R[2, 2]), -math.asin(max(-1.0, min(1.0, R[2, 0]))),
                     math.atan2(R[1, 0], R[0, 0])])


class TpiServer:
    """Serves a TpiEmulator on host:port, one client at a time; start()/close() or serve_forever()."""

    def __init__(self, emulator: TpiEmulator, host: str, port: int = 700) -> None:
        self.emulator = emulator
        self.host = check_loopback(host)
        self._listener = socket.create_server((self.host, port))
        self.port = self._listener.getsockname()[1]
        self._stop = threading.Event()
        self._busy = threading.Lock()
        self._thread: threading.Thread | None = None
        self.refused = 0

    @property
    def url(self) -> str:
        return f"tpi://{self.host}:{self.port}"

    def start(self) -> TpiServer:
        self._thread = threading.Thread(target=self.serve_forever, name=f"tpi {self.url}", daemon=True)
        self._thread.start()
        return self

    def __enter__(self) -> TpiServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def serve_forever(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self._listener], [], [], 0.2)
            if not ready:
                continue
            try:
                conn, _ = self._listener.accept()
            except OSError:
                break
            if not self._busy.acquire(blocking=False):
                self._refuse(conn)
                continue
            threading.Thread(target=self._serve_client, args=(conn,), daemon=True).start()

    def _refuse(self, conn: socket.socket) -> None:
        """The tracker takes one client: tell a second one so, then hang up."""
        self.refused += 1
        with contextlib.suppress(OSError):
            conn.sendall(wire.encode(ErrorPacket(Cmd.UNKNOWN, Status.MULTI_CONNECTIONS_NOT_ALLOWED)))
        conn.close()

    def _serve_client(self, conn: socket.socket) -> None:
        try:
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(0.2)
            rx = wire.Reassembler(from_tracker=False)
            while not self._stop.is_set():
                try:
                    data = conn.recv(65536)
                except TimeoutError:
                    continue
                except OSError:
                    return
                if not data:
                    return
                try:
                    packets = rx.feed(data)
                except wire.WireError as exc:
                    log.warning("client sent garbage, hanging up: %s", exc)
                    return
                for packet in packets:
                    if not self._answer(conn, packet):
                        return
        finally:
            conn.close()
            self._busy.release()

    def _answer(self, conn: socket.socket, packet: wire.Packet) -> bool:
        """Send the reply to one packet; False when the connection is to end (dropped, or gone)."""
        reply = self.emulator.handle(packet)
        if reply.drop:
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)
            return False
        if reply.stall:
            return True
        if reply.delay_s > 0:
            self._stop.wait(reply.delay_s)
        try:
            if reply.garbage:
                conn.sendall(GARBAGE)
            for data in reply.packets:
                for piece in _pieces(data) if reply.split else (data,):
                    conn.sendall(piece)
                    if reply.split:
                        self._stop.wait(0.015)
        except OSError:
            return False
        return True

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._listener.close()


def _pieces(data: bytes) -> list[bytes]:
    """A packet cut inside its header and inside its body: what TCP may deliver to the client."""
    cuts = sorted({c for c in (3, 6, len(data) // 2) if 0 < c < len(data)})
    return [data[a:b] for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True)]
