"""TpiTracker: drivers.base.Tracker on a Leica tracker's emScon TPI server over TCP (docs/tpi-protocol.md).

`tpi://HOST[:PORT][?timeout_s=&mode=3d|6dof&reflector=ID&temperature_c=&pressure_mbar=&humidity_pct=
&sample_rate_hz=&init_timeout_s=]`, port 700 by default. The server takes one client at a time: a second
program connected to the tracker (the vendor's own software included) makes connect() fail with a message
saying so.

connect() (bounded by timeout_s per answer): GetSystemStatus (identity), GetMeasurementStatusInfo and, only
when the tracker is not initialized, Initialize (it moves the head and can take over a minute: bounded by
init_timeout_s, 90 s by default), SetUnits mm/deg/°C/mbar/%RH, SetCoordinateSystemType RHR (x, y, z),
SetMeasurementMode stationary (3d) or 6D stationary (6dof), GetReflectors and SetReflector when asked,
then the weather: SetEnvironmentParams with the URL's values (the others read back first), or
GetEnvironmentParams when the URL gives none (the weather station's reading).

measure(holder, n): one stationary measurement averaged by the tracker over n / sample_rate_hz seconds
(SetStationaryModeParams when n changes): the SMR centre (mm, tracker frame) with the tracker's std.
With an Aim (where the campaign predicts the SMR, tracker frame) the beam is pointed there first:
SetSearchParams (the aim's radius, when it changes), GoPosition to the point, FindReflector at its
distance, then GetMeasurementStatusInfo must say ReflectorFound, and the result must lie within the radius
of the aim; else MeasurementFailed "reflector not found". Without an aim the tracker measures the
reflector its beam is locked on (the holder is the caller's label) and after a beam break the next
measurement first asks FindReflector at the last distance. measure_pose(n):
the 6DoF probe's pose (mode=6dof). Errors: a status or error packet that means "no valid point now"
(beam broken, not locked, busy) -> MeasurementFailed with the tracker's reason; other refusals ->
DriverError; socket loss -> ConnectionLost; no answer in time -> TpiTimeout (a ConnectionLost: the link
is closed, since a late answer could be taken for the next one's); bytes that are not TPI -> TpiGarbage.
"""

from __future__ import annotations

import socket
import time
from typing import Any

import numpy as np

from calib.errors import InputError
from drivers.base import (
    NEST_HOLDER,
    Aim,
    ConnectionLost,
    DriverError,
    Measurement,
    MeasurementFailed,
    PoseMeasurement,
    TrackerInfo,
    TrackerMode,
    TrackerState,
    TrackerStatus,
    Weather,
)
from drivers.tpi import wire
from drivers.tpi.wire import Cmd, CommandAnswer, CommandPacket, ErrorPacket, Status
from drivers.url_options import (
    Choice,
    Number,
    parse_options,
    parse_port,
    split_host,
    split_items,
    split_scheme,
)

SCHEME = "tpi"
DEFAULT_PORT = 700
INIT_TIMEOUT_S = 90.0  # MuffinSpawn/Leica CESAPI/command.py waits 90 s for Initialize, 5 s for the others
HOLDERS = (1, 2, 3)
REFUSED_RETRY_S = 2.0
# URL options: (type, low, high); mode is a word
OPTIONS = {"timeout_s": (float, 0.1, 120.0), "reflector": (int, 0, 1_000_000),
           "temperature_c": (float, -40.0, 80.0), "pressure_mbar": (float, 300.0, 1200.0),
           "humidity_pct": (float, 0.0, 100.0), "sample_rate_hz": (float, 1.0, 10_000.0),
           "init_timeout_s": (float, 1.0, 600.0)}
MODES = tuple(TrackerMode)
# "No valid point now": the campaign retries these and skips the visit after its retries.
RETRYABLE = {
    Status.SERVER_BUSY: TrackerState.BUSY,
    Status.ADM_STARTUP_BUSY: TrackerState.BUSY,
    Status.MEASUREMENT_STATUS_NOT_READY: TrackerState.BEAM_BROKEN,
    Status.SYSTEM_NOT_READY_FOR_MEASUREMENT: TrackerState.NOT_LOCKED,
    Status.NO_STATIONARY_RESULT: TrackerState.NOT_LOCKED,
    Status.SENSOR_NOT_STABLE: TrackerState.NOT_LOCKED,
    Status.BAD_6D_RESULT: TrackerState.NOT_LOCKED,
}


class TpiTimeout(ConnectionLost):
    """The tracker did not answer within the bound; the connection was closed (resume to go on)."""


class TpiGarbage(ConnectionLost):
    """The tracker sent bytes that are not TPI packets; the connection was closed."""


class TrackerInUse(DriverError):
    """The emScon server refused us: it takes one client and another program is connected."""


def open_tracker(url: str, **_context: Any) -> TpiTracker:
    """drivers.registry's entry: a TpiTracker for the URL (not yet connected)."""
    return TpiTracker.from_url(url)


def parse_tpi_url(url: str) -> tuple[str, int, dict[str, object]]:
    """'tpi://HOST[:PORT][?key=value&...]' -> (host, port, options): mode one of TrackerMode, numbers plain
    and in OPTIONS' ranges, each given once (drivers.url_options); one-line DriverError."""
    spec: dict[str, Choice | Number] = {"mode": Choice(tuple(TrackerMode))}
    spec.update({key: Number(kind, lo, hi) for key, (kind, lo, hi) in OPTIONS.items()})
    host, tail = split_host(url, split_scheme(url, SCHEME), "tpi://192.168.0.1")
    where, _, query = tail.partition("?")
    port = DEFAULT_PORT
    if where.startswith(":"):
        port = parse_port(url, where[1:])
    elif where:
        raise DriverError(f"'{url}': use tpi://HOST[:PORT][?options], e.g. tpi://192.168.0.1:700?mode=3d")
    options, _ = parse_options(url, split_items(url, query, "&"), spec)
    return host, port, {key: TrackerMode(str(v)) if key == "mode" else v for key, v in options.items()}


def _failure(what: str, status: int, holder: int | None = None) -> DriverError:
    """The driver error for a non-OK status: MeasurementFailed (with .state) when a retry may succeed."""
    where = f"holder {holder}: " if holder is not None else ""
    text = f"tracker: {where}{what}: {wire.status_name(status)}"
    if status in RETRYABLE:
        exc = MeasurementFailed(text)
        exc.state = RETRYABLE[Status(status)]
        return exc
    if status == Status.MULTI_CONNECTIONS_NOT_ALLOWED:
        return TrackerInUse(f"{text}: another program is connected to the tracker (it takes one client): "
                           "close it, then try again")
    return DriverError(text)


class TpiTracker:
    """A Leica tracker through emScon TPI. Use as a context manager, or connect() / close()."""

    modes = (TrackerMode.POINT_3D, TrackerMode.POSE_6DOF)  # chosen when opened: ?mode=3d|6dof
    has_weather = True  # every result and status carries the air it was measured in
    aims = True  # measure() points the beam at an Aim (GoPosition, FindReflector) before measuring

    def __init__(self, host: str, port: int = DEFAULT_PORT, timeout_s: float = 5.0,
                 mode: TrackerMode | str = TrackerMode.POINT_3D, reflector: int | None = None,
                 temperature_c: float | None = None,
                 pressure_mbar: float | None = None, humidity_pct: float | None = None,
                 sample_rate_hz: float = 200.0, init_timeout_s: float = INIT_TIMEOUT_S) -> None:
        if mode not in MODES:
            raise InputError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        self.host, self.port, self.timeout_s = host, int(port), float(timeout_s)
        self.mode = TrackerMode(mode)
        self.reflector = reflector
        self.environment = {"temperature_c": temperature_c, "pressure_mbar": pressure_mbar,
                            "humidity_pct": humidity_pct}
        self.sample_rate_hz = float(sample_rate_hz)
        self.init_timeout_s = float(init_timeout_s)
        self.url = f"tpi://{host}:{self.port}"
        self.identity = ""
        self._serial: str | None = None  # from GetSystemStatus, once connected
        self._version: str | None = None
        self.reflectors: dict[int, str] = {}
        self.weather: Weather | None = None
        self._sock: socket.socket | None = None
        self._rx = wire.Reassembler(from_tracker=True)
        self._queue: list[wire.Packet] = []
        self._meas_time_ms: int | None = None
        self._relock = False
        self._last_distance_mm: float | None = None
        self._search_radius_mm: float | None = None  # as last sent by SetSearchParams
        self._bound_s = self.timeout_s  # the wait bound of the answer awaited, for the timeout message

    @classmethod
    def from_url(cls, url: str) -> TpiTracker:
        host, port, options = parse_tpi_url(url)
        tracker = cls(host, port, **options)  # type: ignore[arg-type]  # options: parse_tpi_url checked each
        tracker.url = url
        return tracker

    def info(self) -> TrackerInfo:
        """Serial number and emScon version from GetSystemStatus (None before connect())."""
        return TrackerInfo(backend="emscon-tpi", identity=self.identity, model=None, serial=self._serial,
                           software_version=self._version, mode=self.mode)

    @property
    def where(self) -> str:
        return f"{self.host}:{self.port}"

    # ---- lifecycle ----------------------------------------------------------------------------------------
    def connect(self) -> None:
        """Open and set up the link; a refusal for another client is retried for REFUSED_RETRY_S (the
        server may still hold a connection that was just closed, e.g. by the previous run)."""
        deadline = time.monotonic() + REFUSED_RETRY_S
        while True:
            try:
                return self._connect_once()
            except TrackerInUse:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)

    def _connect_once(self) -> None:
        try:
            self._sock = socket.create_connection((self.host, self.port), timeout=self.timeout_s)
        except TimeoutError:
            raise DriverError(f"no emScon server answers at {self.where} within {self.timeout_s:g} s "
                              "(is the tracker on, at this address, port 700?)") from None
        except OSError as exc:
            raise DriverError(f"cannot connect to the tracker at {self.where}: {exc.strerror or exc} "
                              "(is the emScon server running, on this port?)") from None
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._rx, self._queue, self._meas_time_ms = wire.Reassembler(from_tracker=True), [], None
        self._search_radius_mm = None
        try:
            self._set_up()
        except ConnectionLost as exc:
            self.close()
            raise DriverError(f"tracker at {self.where}: setup failed: {exc}") from None
        except DriverError:
            self.close()
            raise

    def _set_up(self) -> None:
        st = self._command(Cmd.GET_SYSTEM_STATUS)
        major, minor, build, serial = (st.values[4], st.values[5], st.values[6], st.values[9]) if st.values \
            else (0, 0, 0, 0)
        self.identity = f"Leica emScon {major}.{minor}.{build}, tracker serial {serial}"
        self._serial, self._version = (str(serial), f"{major}.{minor}.{build}") if st.values else (None, None)
        if not self._initialized():
            self._command(Cmd.INITIALIZE, timeout_s=self.init_timeout_s, what="Initialize")
        self._command(Cmd.SET_UNITS, (wire.LENGTH_MM, wire.ANGLE_DEG, wire.TEMPERATURE_C, wire.PRESSURE_MBAR,
                                      wire.HUMIDITY_RH))
        self._command(Cmd.SET_COORDINATE_SYSTEM_TYPE, (wire.COORDINATES_RHR,))
        mode = wire.MODE_6D_STATIONARY if self.mode is TrackerMode.POSE_6DOF else wire.MODE_STATIONARY
        self._command(Cmd.SET_MEASUREMENT_MODE, (mode,))
        self.reflectors = self._reflectors()
        if self.reflector is not None:
            if self.reflector not in self.reflectors:
                known = ", ".join(f"{i} {n}" for i, n in self.reflectors.items()) or "none"
                raise DriverError(f"tracker at {self.where} has no reflector {self.reflector} "
                                  f"(it has: {known})")
            self._command(Cmd.SET_REFLECTOR, (self.reflector,))
        current = self._command(Cmd.GET_REFLECTOR).values
        if current:
            self.identity += f", reflector {current[0]} {self.reflectors.get(current[0], '')}".rstrip()
        self.weather = self._set_weather()

    def _initialized(self) -> bool:
        info = self._command(Cmd.GET_MEASUREMENT_STATUS_INFO).values
        return bool(info) and bool(info[1] & wire.MSI_INITIALIZED)

    def _reflectors(self) -> dict[int, str]:
        """GetReflectors: one answer packet per reflector, each with the total."""
        first = self._command(Cmd.GET_REFLECTORS)
        if not first.values:
            return {}
        total, found = first.values[0], [first.values]
        deadline = time.monotonic() + self.timeout_s
        while len(found) < total:
            found.append(self._answer(Cmd.GET_REFLECTORS, deadline, "GetReflectors").values)
        return {int(v[1]): wire.utf16_name(v[4]) for v in found if v}

    def _set_weather(self) -> Weather:
        given = {k: v for k, v in self.environment.items() if v is not None}
        if given and len(given) < 3:  # keep what the tracker has for the values not given
            t, p, h = self._command(Cmd.GET_ENVIRONMENT_PARAMS).values
            given = {"temperature_c": t, "pressure_mbar": p, "humidity_pct": h} | given
        if given:
            values = (given["temperature_c"], given["pressure_mbar"], given["humidity_pct"])
            self._command(Cmd.SET_ENVIRONMENT_PARAMS, values)
        t, p, h = self._command(Cmd.GET_ENVIRONMENT_PARAMS).values
        return Weather(float(t), float(p), float(h))

    def close(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None

    def __enter__(self) -> TpiTracker:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- packets ------------------------------------------------------------------------------------------
    def _send(self, packet: CommandPacket) -> None:
        if self._sock is None:
            raise DriverError(f"tracker at {self.where} is not connected: use it in a with block or "
                              "connect()")
        try:
            self._sock.sendall(wire.encode(packet))
        except OSError as exc:
            self.close()
            raise ConnectionLost(f"tracker at {self.where}: connection lost while sending: {exc}") from None

    def _next(self, deadline: float, what: str) -> wire.Packet:
        """The next packet from the tracker, before the deadline."""
        while not self._queue:
            left = deadline - time.monotonic()
            sock = self._sock
            if sock is None:
                raise ConnectionLost(f"tracker at {self.where} is not connected")
            if left <= 0:
                self.close()
                raise TpiTimeout(f"tracker at {self.where} did not answer {what} in time "
                                 f"({self._bound_s:g} s); connection closed")
            sock.settimeout(left)
            try:
                data = sock.recv(65536)
            except TimeoutError:
                continue
            except OSError as exc:
                self.close()
                raise ConnectionLost(f"tracker at {self.where}: connection lost during {what}: "
                                     f"{exc}") from None
            if not data:
                self.close()
                raise ConnectionLost(f"tracker at {self.where} closed the connection during {what}")
            try:
                self._queue.extend(self._rx.feed(data))
            except wire.WireError as exc:
                self.close()
                raise TpiGarbage(f"tracker at {self.where} sent bytes that are not emScon TPI during {what}: "
                                 f"{exc}; connection closed") from None
        return self._queue.pop(0)

    def _answer(self, command: int, deadline: float, what: str) -> CommandAnswer:
        """Skip events until the answer to `command`; an error packet or a non-OK status raises."""
        self._bound_s = round(deadline - time.monotonic(), 3)
        while True:
            pkt = self._next(deadline, what)
            if isinstance(pkt, CommandAnswer) and pkt.command == command:
                if pkt.status != Status.ALL_OK:
                    raise _failure(what, pkt.status)
                return pkt
            if isinstance(pkt, ErrorPacket):
                raise _failure(what, pkt.status)

    def _command(self, command: int, args: tuple = (), timeout_s: float | None = None,
                 what: str | None = None) -> CommandAnswer:
        what = what or Cmd(command).name.title().replace("_", "")
        self._send(CommandPacket(command, args))
        return self._answer(command, time.monotonic() + (timeout_s or self.timeout_s), what)

    # ---- status -------------------------------------------------------------------------------------------
    def status(self) -> TrackerStatus:
        if self._sock is None:
            return TrackerStatus(connected=False, state=TrackerState.ERROR, identity=self.identity)
        ts = self._command(Cmd.GET_TRACKER_STATUS).values
        info = self._command(Cmd.GET_MEASUREMENT_STATUS_INFO).values
        t, p, h = self._command(Cmd.GET_ENVIRONMENT_PARAMS).values
        self.weather = Weather(float(t), float(p), float(h))
        state = {wire.TS_READY: TrackerState.OK, wire.TS_BUSY: TrackerState.BUSY}.get(
            ts[0] if ts else -1, TrackerState.NOT_LOCKED)
        if info and not info[1] & wire.MSI_REFLECTOR_FOUND:
            state = TrackerState.BEAM_BROKEN
        return TrackerStatus(True, state, self.identity, self.weather.temperature_c, self.weather)

    # ---- beam ---------------------------------------------------------------------------------------------
    def go_birdbath(self) -> None:
        """Drive the head to the birdbath (the operator then takes the SMR from there to its nest)."""
        self._command(Cmd.GO_BIRD_BATH, timeout_s=max(self.timeout_s, 30.0))

    def find_reflector(self, distance_mm: float) -> None:
        """Search a reflector about distance_mm away along the current pointing direction."""
        self._command(Cmd.FIND_REFLECTOR, (float(distance_mm),), timeout_s=max(self.timeout_s, 30.0))

    def point_at(self, aim: Aim, holder: int) -> None:
        """Point the beam at the aim and search there for a reflector; MeasurementFailed when none is
        found within the aim's radius (the tracker's FindReflector fails or ReflectorFound stays clear)."""
        point = np.asarray(aim.point_mm, dtype=float)
        where = ", ".join(f"{v:.1f}" for v in point)
        lost = (f"tracker: holder {holder}: reflector not found within {aim.radius_mm:g} mm of the aim "
                f"({where}) mm")
        if aim.radius_mm != self._search_radius_mm:
            self._command(Cmd.SET_SEARCH_PARAMS, (float(aim.radius_mm), round(1000 * self.timeout_s)))
            self._search_radius_mm = aim.radius_mm
        slow = max(self.timeout_s, 30.0)  # the head turns: seconds, not the answer bound of a query
        self._command(Cmd.GO_POSITION, (*map(float, point), 0), timeout_s=slow)
        try:
            self._command(Cmd.FIND_REFLECTOR, (float(np.linalg.norm(point)),), timeout_s=slow)
        except MeasurementFailed as exc:
            raise self._not_found(f"{lost}: {exc}") from None
        info = self._command(Cmd.GET_MEASUREMENT_STATUS_INFO).values
        if info and not info[1] & wire.MSI_REFLECTOR_FOUND:
            raise self._not_found(f"{lost} (ReflectorFound clear)")
        self._relock = False

    @staticmethod
    def _not_found(text: str) -> MeasurementFailed:
        exc = MeasurementFailed(text)
        exc.state = TrackerState.NOT_LOCKED
        return exc

    # ---- measurement --------------------------------------------------------------------------------------
    def _prepare(self, n_samples: int, faults: list[str]) -> float:
        """Stationary time for n samples (sent when it changes) and a re-lock after a beam break."""
        if n_samples < 1:
            raise InputError(f"n_samples must be >= 1, got {n_samples}")
        ms = max(1, round(1000.0 * n_samples / self.sample_rate_hz))
        if ms != self._meas_time_ms:
            self._command(Cmd.SET_STATIONARY_MODE_PARAMS, (ms, 0))
            self._meas_time_ms = ms
        if self._relock and self._last_distance_mm is not None:
            try:
                self.find_reflector(self._last_distance_mm)
                faults.append(f"beam re-found by FindReflector at {self._last_distance_mm:.1f} mm")
            except MeasurementFailed as exc:
                raise MeasurementFailed(f"{exc} (bring the SMR back into the beam, or catch the beam at the "
                                        "birdbath)") from None
        return ms / 1000.0

    def _start(self, holder: int | None, meas_s: float) -> wire.Packet:
        """StartMeasurement and its result packet; failures mapped (a beam break arms the re-lock)."""
        self._send(CommandPacket(Cmd.START_MEASUREMENT))
        deadline = time.monotonic() + self.timeout_s + meas_s
        self._bound_s = self.timeout_s + meas_s
        what = "StartMeasurement"
        while True:
            pkt = self._next(deadline, what)
            if isinstance(pkt, CommandAnswer) and pkt.command == Cmd.START_MEASUREMENT:
                if pkt.status != Status.ALL_OK:
                    raise self._failed(what, pkt.status, holder)
            elif isinstance(pkt, ErrorPacket):
                raise self._failed(what, pkt.status, holder)
            elif isinstance(pkt, wire.SingleMeasResult | wire.ProbeStationaryResult):
                if pkt.status != Status.ALL_OK:
                    raise self._failed("measurement result", pkt.status, holder)
                self._relock = False
                return pkt

    def _failed(self, what: str, status: int, holder: int | None) -> DriverError:
        exc = _failure(what, status, holder)
        if isinstance(exc, MeasurementFailed) and exc.state is TrackerState.BEAM_BROKEN:
            self._relock = True
        return exc

    def measure(self, holder: int, n_samples: int = 50, aim: Aim | None = None) -> Measurement:
        """One stationary point over n_samples / rate of the SMR about `aim` (pointed at first), or without
        an aim of the SMR the beam is on, labelled `holder` (NEST_HOLDER: a nest, which needs an aim)."""
        if holder not in (*HOLDERS, NEST_HOLDER):
            raise InputError(f"holder must be one of {HOLDERS} (or {NEST_HOLDER}, a nest), got {holder}")
        if holder == NEST_HOLDER and aim is None:
            raise InputError("a nest SMR is measured with an aim (its position in the tracker frame)")
        if self.mode is not TrackerMode.POINT_3D:
            raise DriverError(f"{self.url} measures a 6DoF probe (mode=6dof): use measure_pose")
        faults: list[str] = []
        if aim is not None:
            self.point_at(aim, holder)
        meas_s = self._prepare(n_samples, faults)
        r = self._start(holder, meas_s)
        if not isinstance(r, wire.SingleMeasResult):
            raise DriverError(f"tracker at {self.where} sent a 6DoF result in 3d mode")
        xyz = np.array(r.xyz, dtype=float)
        if not np.all(np.isfinite(xyz)) or not np.all(np.isfinite(r.std)):
            raise MeasurementFailed(f"tracker: holder {holder}: result is not finite: {r.xyz}")
        if aim is not None and (off := float(np.linalg.norm(xyz - aim.point_mm))) > aim.radius_mm:
            raise self._not_found(f"tracker: holder {holder}: locked onto a reflector {off:.1f} mm from the "
                                  f"aim (search radius {aim.radius_mm:g} mm): not the one aimed at")
        self._last_distance_mm = float(np.linalg.norm(xyz))
        weather = Weather(r.temperature, r.pressure, r.humidity)
        return Measurement(point_mm=xyz, std_mm=np.array(r.std, dtype=float), n_samples=n_samples,
                           state=TrackerState.OK, holder=holder, samples_mm=xyz[None, :].copy(),
                           faults=tuple(faults), weather=weather)

    def measure_pose(self, n_samples: int = 50) -> PoseMeasurement:
        """The 6DoF probe's pose in the tracker frame (mm), from its position and quaternion."""
        if self.mode is not TrackerMode.POSE_6DOF:
            raise DriverError(f"{self.url} measures SMRs (mode=3d): open it with ?mode=6dof for a probe")
        faults: list[str] = []
        meas_s = self._prepare(n_samples, faults)
        r = self._start(None, meas_s)
        if not isinstance(r, wire.ProbeStationaryResult):
            raise DriverError(f"tracker at {self.where} sent a 3D result in 6dof mode")
        problems = [text for bit, text in wire.ROT_PROBLEMS.items() if r.rotation_status & bit]
        if not r.rotation_status & wire.ROT_STATUS_VALID or problems:
            bits = f"0x{r.rotation_status & 0xFFFFFFFF:08x}"
            raise MeasurementFailed(f"tracker: 6DoF result not valid (rotation status {bits}: "
                                    f"{', '.join(problems) or 'valid bit not set'})")
        pose = np.eye(4)
        pose[:3, :3] = quaternion_matrix(r.quaternion)
        pose[:3, 3] = r.position
        self._last_distance_mm = float(np.linalg.norm(r.position))
        return PoseMeasurement(pose_mm=pose, std_mm=np.array(r.std_position, dtype=float),
                               std_deg=np.array(r.std_rotation, dtype=float), n_samples=n_samples,
                               weather=Weather(r.temperature, r.pressure, r.humidity), faults=tuple(faults))


def quaternion_matrix(q: tuple[float, float, float, float] | np.ndarray) -> np.ndarray:
    """Rotation matrix of a TPI quaternion (q0 scalar): its columns are the probe's axes in the tracker frame.

    Normalised first; a quaternion far from unit length is garbage, not a rotation.
    """
    q = np.asarray(q, dtype=float)
    n = float(np.linalg.norm(q))
    if not (np.isfinite(n) and abs(n - 1.0) < 1e-3):
        raise MeasurementFailed(f"tracker: 6DoF quaternion {q.tolist()} is not a rotation (norm {n:.6g})")
    q0, q1, q2, q3 = q / n
    return np.array([
        [q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3, 2 * (q1 * q2 - q0 * q3), 2 * (q1 * q3 + q0 * q2)],
        [2 * (q1 * q2 + q0 * q3), q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3, 2 * (q2 * q3 - q0 * q1)],
        [2 * (q1 * q3 - q0 * q2), 2 * (q2 * q3 + q0 * q1), q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3],
    ])
