"""emScon TPI packets, byte for byte: literals written by hand from the struct layouts in docs/tpi-protocol.md
(little-endian, 4-byte packing, 8-byte header), not produced by the encoder under test."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.base import MeasurementFailed
from drivers.tpi import wire
from drivers.tpi.client import DriverError, parse_tpi_url, quaternion_matrix
from drivers.tpi.wire import (
    CommandAnswer,
    CommandPacket,
    ErrorPacket,
    ProbeStationaryResult,
    Reassembler,
    SingleMeasResult,
    StatusChange,
    WireError,
)

# IEEE 754 doubles, little-endian, derived by hand (sign, exponent 1023+e, mantissa):
Z = "00" * 8  # 0.0
D20 = "0000000000003440"  # 20.0 = 1.25 * 2^4      -> 0x4034000000000000
D1013_25 = "0000000000aa8f40"  # 1013.25 = 1.979 * 2^9 -> 0x408FAA0000000000
D50 = "0000000000004940"  # 50.0 = 1.5625 * 2^5   -> 0x4049000000000000
D1000 = "0000000000408f40"  # 1000.0 = 1.953 * 2^9 -> 0x408F400000000000
DM250_5 = "0000000000506fc0"  # -250.5              -> 0xC06F500000000000
D0_125 = "000000000000c03f"  # 0.125 = 2^-3         -> 0x3FC0000000000000
D0_5 = "000000000000e03f"  # 0.5                  -> 0x3FE0000000000000
D0_25 = "000000000000d03f"  # 0.25                 -> 0x3FD0000000000000
D2000 = "0000000000409f40"  # 2000.0 = 1.953 * 2^10 -> 0x409F400000000000
D100, D200, D300 = "0000000000005940", "0000000000006940", "0000000000c07240"  # 0x4059.., 0x4069.., 0x4072C..


def h(*words: str) -> bytes:
    return bytes.fromhex("".join(words))


COMMANDS = [
    # Initialize: BasicCommandCT = header (size 12, type 0 command) + command 7
    (CommandPacket(7), h("0c000000", "00000000", "07000000")),
    # SetUnits (5): mm (1), degree (1), Celsius (0), mbar (0), %RH (0): 12 + 5 * 4 = 32 bytes
    (CommandPacket(5, (1, 1, 0, 0, 0)), h("20000000", "00000000", "05000000", "01000000", "01000000",
                                          "00000000", "00000000", "00000000")),
    # SetStationaryModeParams (28): lMeasTime 250 ms, bUseADM 0: 20 bytes
    (CommandPacket(28, (250, 0)), h("14000000", "00000000", "1c000000", "fa000000", "00000000")),
    # FindReflector (63): dAproxDistance 2000.0, a double right after the 12 bytes (no padding at pack 4)
    (CommandPacket(63, (2000.0,)), h("14000000", "00000000", "3f000000", D2000)),
    # SetEnvironmentParams (20): 20 C, 1013.25 mbar, 50 %: 12 + 24 = 36 bytes
    (CommandPacket(20, (20.0, 1013.25, 50.0)), h("24000000", "00000000", "14000000", D20, D1013_25, D50)),
    # SetReflector (40): id 3
    (CommandPacket(40, (3,)), h("10000000", "00000000", "28000000", "03000000")),
    # GoPosition (55 = 0x37): x 1000, y -250.5, z 0.125 (mm, RHR), bUseADM 0: 12 + 24 + 4 = 40 bytes
    (CommandPacket(55, (1000.0, -250.5, 0.125, 0)), h("28000000", "00000000", "37000000", D1000, DM250_5,
                                                      D0_125, "00000000")),
    # SetSearchParams (43 = 0x2b): dSearchRadius 20 mm, lTimeOut 5000 ms (0x1388): 12 + 8 + 4 = 24 bytes
    (CommandPacket(43, (20.0, 5000)), h("18000000", "00000000", "2b000000", D20, "88130000")),
]
FROM_TRACKER = [
    # BasicCommandRT: StartMeasurement (49) answered OK
    (CommandAnswer(49, 0), h("10000000", "00000000", "31000000", "00000000")),
    # ErrorResponseT (type 1): StartMeasurement failed with ES_RS_MeasurementStatusNotReady (10004 = 0x2714)
    (ErrorPacket(49, 10004), h("10000000", "01000000", "31000000", "14270000")),
    # SystemStatusChangeT (type 8): ES_SSC_MeasStatus_NotReady (25)
    (StatusChange(25), h("0c000000", "08000000", "19000000")),
    # GetEnvironmentParamsRT (21): BasicCommandRT + 3 doubles = 40 bytes
    (CommandAnswer(21, 0, (20.0, 1013.25, 50.0)),
     h("28000000", "00000000", "15000000", "00000000", D20, D1013_25, D50)),
    # GetTrackerStatusRT (2): ES_TS_Ready (2)
    (CommandAnswer(2, 0, (2,)), h("14000000", "00000000", "02000000", "00000000", "02000000")),
    # SetUnits refused: ES_RS_NotImplemented (2), no values
    (CommandAnswer(5, 2), h("10000000", "00000000", "05000000", "02000000")),
]
# SingleMeasResultT: header (156 = 0x9c, type 2), status, measMode, bIsTryMode, then 17 doubles
SINGLE = h("9c000000", "02000000", "00000000", "00000000", "00000000",
           D1000, DM250_5, D0_125,  # dVal1..3
           D0_5, D0_25, Z, Z,  # dStd1..3, dStdTotal
           Z, Z, Z, Z, Z, Z, Z,  # dPointingError1..3, dAprioriStd1..3, dAprioriStdTotal
           D20, D1013_25, D50)  # dTemperature, dPressure, dHumidity
# ProbeStationaryResultT: header (376 = 0x178, type 4), status + 9 ints, then 41 doubles
PROBE = h("78010000", "04000000", "00000000", "06000000", "00000000", "00000000", "01000000", "01000000",
          "00000000", "00000000", "00000000", "00000000",
          D100, D200, D300,  # dPosition1..3
          D0_5, D0_5, D0_5, Z, Z, Z, Z, Z, Z, Z, Z, Z, Z, Z,  # std pos 1..3, total, covar x3, apriori x7
          D0_5, D0_5, D0_5, D0_5,  # dQuaternion0..3
          Z, Z, Z, D0_25, D0_25, D0_25,  # dRotationAngleX..Z, dStdDevRotationAngleX..Z
          Z, Z, Z, Z, Z, Z, Z, Z, Z, Z, Z,  # std total, covar x3, apriori std x3, apriori total, covar x3
          D20, D1013_25, D50)


@pytest.mark.parametrize("packet, raw", COMMANDS, ids=lambda x: str(x)[:30])
def test_commands_encode_and_decode_to_the_hand_written_bytes(packet: CommandPacket, raw: bytes) -> None:
    assert wire.encode(packet) == raw
    assert wire.decode(raw, from_tracker=False) == packet


@pytest.mark.parametrize("packet, raw", FROM_TRACKER, ids=lambda x: str(x)[:30])
def test_answers_errors_and_events_encode_and_decode(packet: wire.Packet, raw: bytes) -> None:
    assert wire.encode(packet) == raw
    assert wire.decode(raw, from_tracker=True) == packet


def test_single_measurement_result_layout() -> None:
    assert len(SINGLE) == 156  # 8 header + 12 + 17 * 8: no padding before the first double at pack(4)
    r = wire.decode(SINGLE, from_tracker=True)
    assert isinstance(r, SingleMeasResult)
    assert r.xyz == (1000.0, -250.5, 0.125) and r.std == (0.5, 0.25, 0.0)
    assert (r.temperature, r.pressure, r.humidity) == (20.0, 1013.25, 50.0)
    assert wire.encode(r) == SINGLE


def test_probe_stationary_result_layout_and_its_pose() -> None:
    assert len(PROBE) == 376
    r = wire.decode(PROBE, from_tracker=True)
    assert isinstance(r, ProbeStationaryResult)
    assert r.meas_mode == 6 and r.rotation_status == 1 and r.probe_id == 1
    assert r.position == (100.0, 200.0, 300.0) and r.quaternion == (0.5, 0.5, 0.5, 0.5)
    assert r.std_rotation == (0.25, 0.25, 0.25) and r.humidity == 50.0
    assert wire.encode(r) == PROBE
    # q = (1/2)(1 + i + j + k): 120 deg about (1, 1, 1) maps x -> y -> z -> x (the columns are the axes)
    np.testing.assert_allclose(quaternion_matrix(r.quaternion), [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-15)
    with pytest.raises(MeasurementFailed, match="not a rotation"):
        quaternion_matrix((2.0, 0.0, 0.0, 0.0))


def test_the_reassembler_takes_packets_cut_anywhere() -> None:
    stream = FROM_TRACKER[0][1] + SINGLE + FROM_TRACKER[2][1]
    rx = Reassembler(from_tracker=True)
    got = [p for b in stream for p in rx.feed(bytes([b]))]  # one byte at a time
    assert [type(p) for p in got] == [CommandAnswer, SingleMeasResult, StatusChange] and rx.pending == 0
    rx = Reassembler(from_tracker=True)
    assert rx.feed(stream[:3]) == [] and rx.pending == 3  # inside the header
    assert rx.feed(stream[3:40]) == [FROM_TRACKER[0][0]]  # rest of packet 1, start of packet 2
    assert len(rx.feed(stream[40:])) == 2


@pytest.mark.parametrize("raw, message", [
    (b"\xff\xff\xff\xffHTTP/1.1 400", "not a TPI packet at stream byte 0: packet size -1"),
    (h("10000000", "2a000000", "31000000", "00000000"), "unknown packet type 42"),
    # MuffinSpawn's CESAPI/packet.py packs the header as '<q I' (12 bytes): its results are 4 bytes longer
    (h("a0000000", "02000000") + bytes(152), "SINGLE_MEAS packet of 160 bytes (it has 156)"),
    (h("0c000000", "00000000", "31000000"), "command packet of 12 bytes (at least 16)"),
    (h("14000000", "00000000", "15000000", "00000000", "00000000"),
     "answer to command 21 with 4 value bytes"),
])
def test_garbage_is_a_clear_error_and_poisons_the_stream(raw: bytes, message: str) -> None:
    rx = Reassembler(from_tracker=True)
    with pytest.raises(WireError, match=message.replace("(", r"\(").replace(")", r"\)")):
        rx.feed(raw)
    with pytest.raises(WireError):  # no resync: the rest of the stream cannot be trusted
        rx.feed(FROM_TRACKER[0][1])


def test_good_packets_before_garbage_are_kept_and_the_error_follows() -> None:
    rx = Reassembler(from_tracker=True)
    assert rx.feed(FROM_TRACKER[1][1] + b"\xff" * 12) == [FROM_TRACKER[1][0]]
    with pytest.raises(WireError, match="stream byte 16"):
        rx.feed(b"")


def test_direction_matters_a_host_sends_only_commands() -> None:
    with pytest.raises(WireError, match="a host sends only command packets"):
        Reassembler(from_tracker=False).feed(SINGLE)
    # the same 16 bytes are a command with arguments one way and an answer the other
    raw = FROM_TRACKER[0][1]
    assert wire.decode(raw, from_tracker=True) == CommandAnswer(49, 0)
    assert wire.decode(raw, from_tracker=False) == CommandPacket(49)


def test_status_names_and_reflector_names() -> None:
    assert wire.status_name(10004) == "ES_RS_MeasurementStatusNotReady (10004)"
    assert wire.status_name(92) == "ES_RS_6DModeNotAllowed (92)" and wire.status_name(4242) == "status 4242"
    field = wire.name_field("RRR 1.5in")
    assert len(field) == 64 and field[:4] == b"R\x00R\x00" and wire.utf16_name(field) == "RRR 1.5in"


def test_tpi_urls_are_checked() -> None:
    assert parse_tpi_url("tpi://192.168.0.1") == ("192.168.0.1", 700, {})
    assert parse_tpi_url("tpi://[::1]:7000?mode=6dof&reflector=2&temperature_c=21.5") == (
        "::1", 7000, {"mode": "6dof", "reflector": 2, "temperature_c": 21.5})
    for url, message in [("tpi://", "has no host"), ("tpi://h?mode=4d", "use mode=3d or mode=6dof"),
                         ("tpi://h?speed=1", "unknown option 'speed'"),
                         ("tpi://h:x", "port must be a number"),
                         ("tpi://h?humidity_pct=120", "outside [0, 100]"),
                         ("tpi://h?reflector=a", "not an integer")]:
        with pytest.raises(DriverError, match=message.replace("[", r"\[")):
            parse_tpi_url(url)
