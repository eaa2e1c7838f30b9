"""emScon TPI packets as dataclasses <-> bytes, and a stream reassembler. Pure: no sockets, no clocks.

Facts (sizes, numbers, layouts) are in docs/tpi-protocol.md with their sources. Every packet is a C struct
packed to 4 bytes, little-endian, starting with an 8-byte header (int32 size of the whole packet, int32
type). With 4-byte packing and only 4- and 8-byte fields no padding appears, so the layouts are struct
formats with '<' (standard sizes, no alignment). Command and answer packets share type 0: which one a
packet is depends on the direction, so decoding takes `from_tracker`.
"""

from __future__ import annotations

import dataclasses
import struct
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any, ClassVar

HEADER = struct.Struct("<ii")  # lPacketSize ('long': 4 bytes on the Windows ABI emScon uses), ES_DataType
MAX_PACKET_BYTES = 1 << 20  # none of the packets used here comes near; a larger size field is garbage


class WireError(ValueError):
    """Bytes that are not an emScon TPI packet: the stream cannot be trusted after it (no resync marker)."""


class DataType(IntEnum):  # ES_DataType
    COMMAND = 0
    ERROR = 1
    SINGLE_MEAS = 2
    MULTI_MEAS = 3
    PROBE_STATIONARY = 4
    PROBE_CONTINUOUS = 5
    NIVEL = 6
    REFLECTOR_POS = 7
    SYSTEM_STATUS_CHANGE = 8
    SINGLE_MEAS2 = 9
    MULTI_MEAS2 = 10
    PROBE_POS = 11


class Cmd(IntEnum):  # ES_Command: the ones localcal sends (and a few the emulator answers)
    GET_SYSTEM_STATUS = 1
    GET_TRACKER_STATUS = 2
    SET_UNITS = 5
    INITIALIZE = 7
    SET_ENVIRONMENT_PARAMS = 20
    GET_ENVIRONMENT_PARAMS = 21
    SET_MEASUREMENT_MODE = 24
    SET_COORDINATE_SYSTEM_TYPE = 26
    SET_STATIONARY_MODE_PARAMS = 28
    SET_REFLECTOR = 40
    GET_REFLECTOR = 41
    GET_REFLECTORS = 42
    START_MEASUREMENT = 49
    SET_SEARCH_PARAMS = 43
    GO_BIRD_BATH = 54
    GO_POSITION = 55
    POINT_LASER = 58
    FIND_REFLECTOR = 63
    UNKNOWN = 64
    GET_MEASUREMENT_STATUS_INFO = 122


class Status(IntEnum):  # ES_ResultStatus: the values localcal names (any other int decodes as itself)
    ALL_OK = 0
    SERVER_BUSY = 1
    NOT_IMPLEMENTED = 2
    WRONG_PARAMETER = 3
    WRONG_PARAMETER1 = 4
    WRONG_CURRENT_REFLECTOR = 23
    NO_TP_FOUND = 26
    NO_WEATHERMONITOR_FOUND = 27
    USAGE_CONFLICT = 35
    UNKNOWN = 36
    NO_DISTANCE_SET = 37
    NO_TRACKER_CONNECTED = 38
    TRACKER_NOT_INITIALIZED = 39
    MODULE_TIMED_OUT = 41
    METEO_DATA_OUT_OF_RANGE = 57
    MODE_6D_NOT_ALLOWED = 92
    BAD_6D_RESULT = 93
    NO_TEMPERATURE_FROM_WM = 94
    NO_PRESSURE_FROM_WM = 95
    NO_HUMIDITY_FROM_WM = 96
    MEASUREMENT_STATUS_NOT_READY = 10004
    ADM_STARTUP_BUSY = 10005
    NO_STATIONARY_RESULT = 10009
    SENSOR_NOT_LEVELED = 10010
    MULTI_CONNECTIONS_NOT_ALLOWED = 10011
    SENSOR_NOT_WARMED_UP = 10012
    SENSOR_NOT_STABLE = 10013
    SYSTEM_NOT_READY_FOR_MEASUREMENT = 10014
    COMMUNICATION_WITH_SENSOR_FAILED = 10015


# The header's spelling of each name above, for messages (ES_RS_ + this).
STATUS_NAMES = {
    0: "AllOK", 1: "ServerBusy", 2: "NotImplemented", 3: "WrongParameter", 4: "WrongParameter1",
    23: "WrongCurrentReflector", 26: "NoTPFound", 27: "NoWeathermonitorFound", 35: "UsageConflict",
    36: "Unknown", 37: "NoDistanceSet", 38: "NoTrackerConnected", 39: "TrackerNotInitialized",
    41: "ModuleTimedOut", 57: "MeteoDataOutOfRange", 92: "6DModeNotAllowed", 93: "Bad6DResult",
    94: "NoTemperatureFromWM", 95: "NoPressureFromWM", 96: "NoHumidityFromWM",
    10004: "MeasurementStatusNotReady", 10005: "ADMStartUpBusy", 10009: "NoStationaryResult",
    10010: "SensorNotLeveled", 10011: "MultiConnectionsNotAllowed", 10012: "SensorNotWarmedUp",
    10013: "SensorNotStable", 10014: "SystemNotReadyForMeasurement", 10015: "CommunicationWithSensorFailed",
}


def status_name(code: int) -> str:
    """'ES_RS_MeasurementStatusNotReady (10004)' for messages; a code localcal does not name by number."""
    name = STATUS_NAMES.get(int(code))
    return f"ES_RS_{name} ({code})" if name else f"status {code}"


# enum values (ES_LengthUnit, ES_AngleUnit, ES_TemperatureUnit, ES_PressureUnit, ES_HumidityUnit, ...)
LENGTH_MM, ANGLE_DEG, TEMPERATURE_C, PRESSURE_MBAR, HUMIDITY_RH = 1, 1, 0, 0, 0
COORDINATES_RHR = 0  # ES_CS_RHR: right-handed rectangular x, y, z
MODE_STATIONARY, MODE_6D_STATIONARY = 0, 6  # ES_MeasMode
TS_NOT_READY, TS_BUSY, TS_READY, TS_6D_INVALID = 0, 1, 2, 3  # ES_TrackerStatus
TPS_INITIALIZED = 5  # ES_TrackerProcessorStatus
MSI_REFLECTOR_FOUND, MSI_INITIALIZED = 2048, 65536  # ES_MeasurementStatusInfo flags
SSC_MEAS_NOT_READY, SSC_MEAS_READY = 25, 27  # ES_SystemStatusChange (MeasStatus_NotReady / _Ready)
# RotationStatus bit field (lRotationStatus of 6DoF results; MSVC allocates bit fields from bit 0)
ROT_STATUS_VALID = 1 << 0
ROT_PROBLEMS = {1 << 1: "6D error", 1 << 2: "not enough LEDs", 1 << 3: "RMS too high",
                1 << 4: "angle out of range", 1 << 5: "6D values frozen", 1 << 6: "distance out of range"}

# Arguments after the 12-byte BasicCommandCT, per command (none for the others).
COMMAND_ARGS: dict[int, struct.Struct] = {
    Cmd.SET_UNITS: struct.Struct("<5i"),  # length, angle, temperature, pressure, humidity units
    Cmd.SET_ENVIRONMENT_PARAMS: struct.Struct("<3d"),  # temperature, pressure, humidity
    Cmd.SET_MEASUREMENT_MODE: struct.Struct("<i"),
    Cmd.SET_COORDINATE_SYSTEM_TYPE: struct.Struct("<i"),
    Cmd.SET_STATIONARY_MODE_PARAMS: struct.Struct("<ii"),  # lMeasTime (ms), bUseADM
    Cmd.SET_REFLECTOR: struct.Struct("<i"),  # iInternalReflectorId
    Cmd.FIND_REFLECTOR: struct.Struct("<d"),  # dAproxDistance
    Cmd.SET_SEARCH_PARAMS: struct.Struct("<di"),  # SearchParamsDataT: dSearchRadius, lTimeOut (ms)
    Cmd.GO_POSITION: struct.Struct("<3di"),  # dVal1..3 (the coordinate system set: x, y, z), bUseADM
    Cmd.POINT_LASER: struct.Struct("<3d"),  # dVal1..3
}
# Values after the 16-byte BasicCommandRT of an answer, per command (none for the others).
ANSWER_VALUES: dict[int, struct.Struct] = {
    # lastResultStatus, trackerProcessorStatus, laserStatus, admStatus, version major/minor/build,
    # weatherMonitorStatus, lFlagsValue, lTrackerSerialNumber
    Cmd.GET_SYSTEM_STATUS: struct.Struct("<10i"),
    Cmd.GET_TRACKER_STATUS: struct.Struct("<i"),
    Cmd.GET_ENVIRONMENT_PARAMS: struct.Struct("<3d"),
    Cmd.GET_REFLECTOR: struct.Struct("<i"),
    # iTotalReflectors, iInternalReflectorId, targetType, dSurfaceOffset, cReflectorName[32] (UTF-16)
    Cmd.GET_REFLECTORS: struct.Struct("<3id64s"),
    Cmd.GET_MEASUREMENT_STATUS_INFO: struct.Struct("<ii"),  # lastResultStatus, lMeasurementStatusInfo
}
_CMD_HEAD = struct.Struct("<i")  # command
_ANSWER_HEAD = struct.Struct("<ii")  # command, status


def _f(fmt: str) -> Any:
    """A packet field and its struct code ('i', 'd', '3d': a tuple of 3): the one declaration of a layout."""
    return field(metadata={"fmt": fmt})


@dataclass(frozen=True)
class CommandPacket:
    """A command, host -> tracker: ES_Command number and its arguments (COMMAND_ARGS)."""

    command: int
    args: tuple[Any, ...] = ()


@dataclass(frozen=True)
class CommandAnswer:
    """The tracker's answer to a command (same number), its ES_ResultStatus and values (ANSWER_VALUES)."""

    command: int
    status: int
    values: tuple[Any, ...] = ()


@dataclass(frozen=True)
class ErrorPacket:
    """ErrorResponseT: a command failed, or an unsolicited error (e.g. a beam break)."""

    KIND: ClassVar[DataType] = DataType.ERROR
    command: int = _f("i")
    status: int = _f("i")


@dataclass(frozen=True)
class StatusChange:
    """SystemStatusChangeT: an event (units changed, measurement status ready / not ready, ...)."""

    KIND: ClassVar[DataType] = DataType.SYSTEM_STATUS_CHANGE
    change: int = _f("i")


@dataclass(frozen=True)
class SingleMeasResult:
    """SingleMeasResultT: one stationary 3D point (units as set; x, y, z with RHR coordinates)."""

    KIND: ClassVar[DataType] = DataType.SINGLE_MEAS
    status: int = _f("i")
    meas_mode: int = _f("i")
    try_mode: int = _f("i")
    xyz: tuple[float, float, float] = _f("3d")
    std: tuple[float, float, float] = _f("3d")
    std_total: float = _f("d")
    pointing_error: tuple[float, float, float] = _f("3d")
    apriori_std: tuple[float, float, float] = _f("3d")
    apriori_std_total: float = _f("d")
    temperature: float = _f("d")
    pressure: float = _f("d")
    humidity: float = _f("d")


@dataclass(frozen=True)
class ProbeStationaryResult:
    """ProbeStationaryResultT: one stationary 6DoF probe pose (position, quaternion q0 = scalar part)."""

    KIND: ClassVar[DataType] = DataType.PROBE_STATIONARY
    status: int = _f("i")
    meas_mode: int = _f("i")
    try_mode: int = _f("i")
    trigger_status: int = _f("i")
    rotation_status: int = _f("i")
    probe_id: int = _f("i")
    field_number: int = _f("i")
    tip_status: int = _f("i")
    tip_adapter_id: int = _f("i")
    tip_adapter_interface: int = _f("i")
    position: tuple[float, float, float] = _f("3d")
    std_position: tuple[float, float, float] = _f("3d")
    std_position_total: float = _f("d")
    covar_position: tuple[float, float, float] = _f("3d")  # 12, 13, 23
    apriori_std_position: tuple[float, float, float] = _f("3d")
    apriori_std_position_total: float = _f("d")
    apriori_covar_position: tuple[float, float, float] = _f("3d")
    quaternion: tuple[float, float, float, float] = _f("4d")  # q0 (scalar), q1, q2, q3
    rotation_angles: tuple[float, float, float] = _f("3d")  # X, Y, Z
    std_rotation: tuple[float, float, float] = _f("3d")
    std_rotation_total: float = _f("d")
    covar_rotation: tuple[float, float, float] = _f("3d")  # XY, XZ, YZ
    apriori_std_rotation: tuple[float, float, float] = _f("3d")
    apriori_std_rotation_total: float = _f("d")
    apriori_covar_rotation: tuple[float, float, float] = _f("3d")
    temperature: float = _f("d")
    pressure: float = _f("d")
    humidity: float = _f("d")


@dataclass(frozen=True)
class ReflectorPos:
    """ReflectorPosResultT: the locked reflector's position, sent at up to 10 Hz when switched on."""

    KIND: ClassVar[DataType] = DataType.REFLECTOR_POS
    status: int = _f("i")
    xyz: tuple[float, float, float] = _f("3d")


@dataclass(frozen=True)
class OtherPacket:
    """A packet of a known type that localcal does not use (nivel, continuous results...): skipped."""

    type: int
    body: bytes


Packet = (CommandPacket | CommandAnswer | ErrorPacket | StatusChange | SingleMeasResult
          | ProbeStationaryResult | ReflectorPos | OtherPacket)
Fixed = ErrorPacket | StatusChange | SingleMeasResult | ProbeStationaryResult | ReflectorPos
FIXED: dict[DataType, type[Fixed]] = {c.KIND: c for c in (ErrorPacket, StatusChange, SingleMeasResult,
                                                          ProbeStationaryResult, ReflectorPos)}


Layout = tuple[struct.Struct, tuple[tuple[str, int], ...]]


def _layout(cls: type[Fixed]) -> Layout:
    """The struct of a fixed packet's body and its fields as (name, count; 0 = a scalar), from the fields."""
    fs = dataclasses.fields(cls)
    codes = [f.metadata["fmt"] for f in fs]
    counts = tuple((f.name, int(c[:-1]) if len(c) > 1 else 0) for f, c in zip(fs, codes, strict=True))
    return struct.Struct("<" + "".join(codes)), counts


_LAYOUTS: dict[type, Layout] = {cls: _layout(cls) for cls in FIXED.values()}


def _pack_fixed(p: Fixed) -> bytes:
    body, names = _LAYOUTS[type(p)]
    flat: list[Any] = []
    for name, count in names:
        value = getattr(p, name)
        flat += list(value) if count else [value]
    return body.pack(*flat)


def _unpack_fixed(cls: type[Fixed], body: bytes) -> Fixed:
    fmt, names = _LAYOUTS[cls]
    flat = fmt.unpack(body)
    values: dict[str, Any] = {}
    at = 0
    for name, count in names:
        values[name] = tuple(flat[at:at + count]) if count else flat[at]
        at += count or 1
    return cls(**values)


_FIXED_SIZE = {kind: HEADER.size + _LAYOUTS[cls][0].size for kind, cls in FIXED.items()}


def _pack(kind: int, body: bytes) -> bytes:
    return HEADER.pack(HEADER.size + len(body), kind) + body


def encode(packet: Packet) -> bytes:
    """The bytes of one packet."""
    if isinstance(packet, CommandPacket):
        fmt = COMMAND_ARGS.get(packet.command)
        args = fmt.pack(*packet.args) if fmt else b""
        if fmt is None and packet.args:
            raise ValueError(f"command {packet.command} takes no arguments here, got {packet.args}")
        return _pack(DataType.COMMAND, _CMD_HEAD.pack(packet.command) + args)
    if isinstance(packet, CommandAnswer):
        fmt = ANSWER_VALUES.get(packet.command)
        values = fmt.pack(*packet.values) if fmt and packet.values else b""
        return _pack(DataType.COMMAND, _ANSWER_HEAD.pack(packet.command, packet.status) + values)
    if isinstance(packet, OtherPacket):
        return _pack(packet.type, packet.body)
    if isinstance(packet, Fixed):
        return _pack(packet.KIND, _pack_fixed(packet))
    raise TypeError(f"not a TPI packet: {packet!r}")


def check_header(size: int, kind: int, from_tracker: bool) -> None:
    """Raise WireError unless (size, type) can start a packet in this direction."""
    if not HEADER.size <= size <= MAX_PACKET_BYTES:
        raise WireError(f"packet size {size} outside {HEADER.size}..{MAX_PACKET_BYTES} (type field {kind})")
    try:
        dtype = DataType(kind)
    except ValueError:
        raise WireError(f"unknown packet type {kind} (size {size})") from None
    want = _FIXED_SIZE.get(dtype)
    if want is not None and size != want:
        raise WireError(f"{dtype.name} packet of {size} bytes (it has {want})")
    if dtype is DataType.COMMAND:
        least = HEADER.size + (_ANSWER_HEAD.size if from_tracker else _CMD_HEAD.size)
        if size < least:
            raise WireError(f"command packet of {size} bytes (at least {least})")
    if not from_tracker and dtype is not DataType.COMMAND:
        raise WireError(f"a host sends only command packets, got type {dtype.name}")


def decode(data: bytes, from_tracker: bool) -> Packet:
    """One whole packet (exactly its bytes) -> its dataclass. WireError when it is not one."""
    if len(data) < HEADER.size:
        raise WireError(f"{len(data)} bytes is shorter than a packet header")
    size, kind = HEADER.unpack_from(data)
    check_header(size, kind, from_tracker)
    if size != len(data):
        raise WireError(f"packet says {size} bytes, got {len(data)}")
    body = data[HEADER.size:]
    dtype = DataType(kind)
    if dtype is DataType.COMMAND:
        return _decode_answer(body) if from_tracker else _decode_command(body)
    cls = FIXED.get(dtype)
    return _unpack_fixed(cls, body) if cls is not None else OtherPacket(kind, bytes(body))


def _decode_command(body: bytes) -> CommandPacket:
    (command,) = _CMD_HEAD.unpack_from(body)
    rest = body[_CMD_HEAD.size:]
    fmt = COMMAND_ARGS.get(command)
    if fmt is None:
        return CommandPacket(command)  # the arguments of commands localcal does not parse are not checked
    if len(rest) != fmt.size:
        raise WireError(f"command {command} with {len(rest)} argument bytes (it has {fmt.size})")
    return CommandPacket(command, fmt.unpack(rest))


def _decode_answer(body: bytes) -> CommandAnswer:
    command, status = _ANSWER_HEAD.unpack_from(body)
    rest = body[_ANSWER_HEAD.size:]
    fmt = ANSWER_VALUES.get(command)
    if fmt is None or not rest:  # a failed command may come back without its values
        return CommandAnswer(command, status)
    if len(rest) != fmt.size:
        raise WireError(f"answer to command {command} with {len(rest)} value bytes (it has {fmt.size})")
    return CommandAnswer(command, status, fmt.unpack(rest))


def utf16_name(raw: bytes) -> str:
    """A fixed unsigned short[32] UNICODE name field -> str (up to the first NUL)."""
    text = raw.decode("utf-16-le", errors="replace")
    return text.split("\0", 1)[0]


def name_field(text: str) -> bytes:
    """str -> the 64-byte unsigned short[32] field (NUL padded, cut at 31 characters)."""
    return text[:31].encode("utf-16-le").ljust(64, b"\0")


class Reassembler:
    """Turns the bytes of a TCP stream, cut anywhere, into whole packets.

    feed() returns the packets completed so far; a header that cannot start a packet raises WireError and
    poisons the reassembler (a byte stream without sync markers cannot be trusted after garbage).
    """

    def __init__(self, from_tracker: bool) -> None:
        self.from_tracker = from_tracker
        self._buf = bytearray()
        self._error: WireError | None = None
        self.offset = 0  # stream offset of the start of _buf, for messages

    @property
    def pending(self) -> int:
        """Bytes held of a packet not yet complete."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[Packet]:
        if self._error is not None:
            raise self._error
        self._buf += data
        out: list[Packet] = []
        while len(self._buf) >= HEADER.size:
            size, kind = HEADER.unpack_from(self._buf)
            try:
                check_header(size, kind, self.from_tracker)
            except WireError as exc:
                head = bytes(self._buf[:16]).hex(" ")
                at = self.offset
                self._error = WireError(f"not a TPI packet at stream byte {at}: {exc} (bytes {head})")
                if out:  # the whole packets before the garbage are good: the error comes with the next feed
                    return out
                raise self._error from None
            if len(self._buf) < size:
                break
            chunk = bytes(self._buf[:size])
            del self._buf[:size]
            try:
                out.append(decode(chunk, self.from_tracker))
            except WireError as exc:
                self._error = WireError(f"bad TPI packet at stream byte {self.offset}: {exc}")
                raise self._error from None
            self.offset += size
        return out
