"""The tracker line protocol: framing and CRC against known values, and the serial backend against scripted
exchanges (PyMeasure `expected_protocol` style: the bytes the host must send, the bytes the tracker replies).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import serial

from drivers.base import DriverError, MeasurementFailed, TrackerState
from drivers.serial_adapter import SerialAdapter
from drivers.serial_tracker import SerialTracker
from drivers.tracker_protocol import (
    End,
    Error,
    FrameError,
    Identity,
    Point,
    Status,
    crc16,
    decode_command,
    decode_reply,
    encode_command,
    encode_end,
    encode_error,
    encode_identity,
    encode_point,
    encode_status,
    fmt_mm,
    frame,
    unframe,
)

pytestmark = pytest.mark.timeout(30)

CRLF = b"\r\n"
PT = encode_point(7, 2, 13, np.array([1234.56789, -0.00004, -98765.4321]))


# ---- framing --------------------------------------------------------------------------------------------


def test_crc_is_ccitt_false_check_value() -> None:
    # The catalogue check value of CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over "123456789".
    assert crc16(b"123456789") == 0x29B1


def test_frame_layout_and_round_trip() -> None:
    line = frame(["ST", "001", "OK", "+20.00"])
    assert line == b"$ST,001,OK,+20.00*%04X" % crc16(b"ST,001,OK,+20.00")
    assert unframe(line) == (["ST", "001", "OK", "+20.00"], False)


def test_point_fixed_format_and_decode() -> None:
    assert PT.startswith(b"$PT,007,2,0013,+01234.5679,-00000.0000,-98765.4321*")
    msg, garbage = decode_reply(PT)
    assert msg == Point(7, 2, 13, (1234.5679, -0.0, -98765.4321)) and not garbage


def test_every_reply_kind_round_trips() -> None:
    ident = decode_reply(encode_identity(3, "ACME", "T1", "42", "1.0"))[0]
    assert ident == Identity(3, "ACME", "T1", "42", "1.0")
    st = decode_reply(encode_status(4, TrackerState.BEAM_BROKEN, -5.5))[0]
    assert st == Status(4, TrackerState.BEAM_BROKEN, -5.5)
    assert decode_reply(encode_end(5, 3, 50))[0] == End(5, 3, 50)
    err = decode_reply(encode_error(6, "RNGE", "holder 1: out of range, *really*"))[0]
    assert isinstance(err, Error) and err.state is TrackerState.OUT_OF_RANGE and "*" not in err.message
    assert decode_reply(encode_error(None, "CRC", "x"))[0].state is None


def test_every_single_bit_flip_is_rejected() -> None:
    for i in range(len(PT)):
        for bit in range(8):
            bad = bytearray(PT)
            bad[i] ^= 1 << bit
            with pytest.raises(FrameError):
                decode_reply(bytes(bad))


def test_every_truncation_is_rejected() -> None:
    for n in range(len(PT)):
        with pytest.raises(FrameError):
            decode_reply(PT[:n])


def test_crc_valid_but_malformed_fields_are_rejected() -> None:
    for fields in (["PT", "001", "4", "0000", "+00001.0000", "+00001.0000", "+00001.0000"],  # holder 4
                   ["PT", "001", "1", "0000", "+1.0", "+00001.0000", "+00001.0000"],  # short number
                   ["PT", "001", "1", "0000", "+00001.0000", "+00001.0000"],  # missing z
                   ["ZZ", "001"], ["ST", "1", "OK", "+20.00"], ["ER", "001", "WHAT", "x"]):
        with pytest.raises(FrameError):
            decode_reply(frame(fields))


def test_garbage_before_the_frame_is_skipped_and_flagged() -> None:
    msg, garbage = decode_reply(b"\x00\xff$Q" + PT)
    assert garbage and isinstance(msg, Point) and msg.index == 13


def test_commands_round_trip_and_bad_ones_are_named() -> None:
    cmd = decode_command(encode_command("MS", 1234, 3, 50))
    assert (cmd.name, cmd.seq, cmd.args) == ("MS", 234, ("3", "50"))
    with pytest.raises(ValueError, match="SYNT"):
        decode_command(frame(["XX", "001"]))
    with pytest.raises(ValueError, match="ARG"):
        decode_command(frame(["MS", "001", "1"]))
    with pytest.raises(ValueError, match="wrong argument count"):
        encode_command("ID", 1, 5)
    with pytest.raises(ValueError, match="outside"):
        fmt_mm(1e5)


# ---- scripted exchanges ---------------------------------------------------------------------------------


class ScriptedPort(serial.SerialBase):
    """A port that checks each line the host writes against a script and answers with the scripted bytes."""

    script: list[tuple[bytes, bytes | None]] = []

    def open(self) -> None:
        self._rx = bytearray()
        self.is_open = True

    def close(self) -> None:
        self.is_open = False

    def _reconfigure_port(self, *a: object, **k: object) -> None:
        pass

    @property
    def in_waiting(self) -> int:
        return len(self._rx)

    def write(self, data: bytes) -> int:
        assert self.script, f"unexpected write {data!r}"
        sent, reply = self.script.pop(0)
        assert data == sent
        self._rx += reply or b""
        return len(data)

    def read(self, size: int = 1) -> bytes:
        if not self._rx:
            time.sleep(self._timeout or 0)
        out = bytes(self._rx[:size])
        del self._rx[:size]
        return out

    def reset_input_buffer(self) -> None:
        self._rx.clear()

    def flush(self) -> None:
        pass


@contextmanager
def expected_protocol(monkeypatch: pytest.MonkeyPatch, pairs: list[tuple[bytes, bytes | None]],
                      **options: object) -> Iterator[SerialTracker]:
    """A connected SerialTracker whose port must see exactly `pairs` (CR LF added to both sides)."""
    ScriptedPort.script = [(s + CRLF, None if r is None else b"".join(x + CRLF for x in r.split(CRLF)))
                           for s, r in pairs]

    def fake_for_url(url: str, **kw: object) -> ScriptedPort:
        port = ScriptedPort(None, **kw)
        port.port = url
        port.open()
        return port

    monkeypatch.setattr(serial, "serial_for_url", fake_for_url)
    tracker = SerialTracker("script://", timeout_s=0.05, retries=2, state_wait_s=0.0, **options)
    tracker.connect()
    try:
        yield tracker
    finally:
        tracker.close()
    assert ScriptedPort.script == [], "the host did not send every expected line"


# The exchanges below are written out byte for byte (PyMeasure's expected_protocol style), not built with
# the encoder under test: a change of the wire format or of the CRC fails them. CR LF is added by the helper.
ID_PAIR = (b"$ID,001*2AB2", b"$ID,001,ACME,T1,42,1.0*67EC")


def test_identify_and_status(monkeypatch: pytest.MonkeyPatch) -> None:
    pairs = [ID_PAIR, (b"$ST,002*820D", b"$ST,002,NLCK,+21.25*6FFF")]
    with expected_protocol(monkeypatch, pairs) as t:
        st = t.status()
    assert st.connected and st.state is TrackerState.NOT_LOCKED and st.temperature_c == 21.25
    assert st.identity == "ACME T1 s/n 42 fw 1.0"


def test_measure_averages_the_samples(monkeypatch: pytest.MonkeyPatch) -> None:
    reply = CRLF.join([b"$PT,002,3,0000,+00001.0000,+00002.0000,+00003.0000*C810",
                       b"$PT,002,3,0001,+00001.0200,+00002.0000,+00002.9000*A040",
                       b"$PT,002,3,0002,+00001.0400,+00002.0000,+00003.1000*138B",
                       b"$EN,002,3,0003*8213"])
    with expected_protocol(monkeypatch, [ID_PAIR, (b"$MS,002,3,3*CFFA", reply)]) as t:
        m = t.measure(3, 3)
    rows = [[1.0, 2.0, 3.0], [1.02, 2.0, 2.9], [1.04, 2.0, 3.1]]
    np.testing.assert_allclose(m.point_mm, [1.02, 2.0, 3.0])
    np.testing.assert_allclose(m.std_mm, np.std(rows, axis=0, ddof=1))
    assert m.n_samples == 3 and m.holder == 3 and m.state is TrackerState.OK and m.faults == ()


def test_a_bad_sample_line_is_dropped_and_asked_for_again(monkeypatch: pytest.MonkeyPatch) -> None:
    # sample 1's x changed from 3 to 2 in transit: the CRC (43D3) no longer matches
    burst = CRLF.join([b"$PT,002,1,0000,+00001.0000,+00001.0000,+00001.0000*DEA5",
                       b"$PT,002,1,0001,+00002.0000,+00003.0000,+00003.0000*43D3",
                       b"$EN,002,1,0002*1972"])
    again = CRLF.join([b"$PT,003,1,0000,+00005.0000,+00005.0000,+00005.0000*4B33", b"$EN,003,1,0001*6EC2"])
    pairs = [ID_PAIR, (b"$MS,002,1,2*B1BB", burst), (b"$MS,003,1,1*2B89", again)]
    with expected_protocol(monkeypatch, pairs) as t:
        m = t.measure(1, 2)
    np.testing.assert_allclose(m.point_mm, [3.0, 3.0, 3.0])  # (1 + 5) / 2: the corrupted line never counted
    assert any("checksum" in f for f in m.faults) and any("lost in transit" in f for f in m.faults)


def test_an_unreadable_command_is_resent_at_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """`ER,---,CRC`: the tracker could not read the command (nor its SEQ); it is resent without waiting
    out the timeout, and the resend is what counts."""
    garbled = b"$ER,---,CRC,bad command line: checksum mismatch*A744"
    pairs = [ID_PAIR, (b"$ST,002*820D", garbled),
             (b"$ST,003*922C", b"$ST,003,OK,+20.00*85F7"),
             (b"$MS,004,1,1*4C5D", garbled),
             (b"$MS,005,1,1*E60C", b"$PT,005,1,0000,+00002.0000,+00002.0000,+00002.0000*CCB3\r\n"
                                   b"$EN,005,1,0001*EE09")]
    with expected_protocol(monkeypatch, pairs) as t:
        t.link.timeout_s = 2.0  # a skipped `---` reply would cost this twice
        t0 = time.monotonic()
        st = t.status()
        m = t.measure(1, 1)
        elapsed = time.monotonic() - t0
    assert st.state is TrackerState.OK
    np.testing.assert_allclose(m.point_mm, [2.0, 2.0, 2.0])
    assert any("rejected command: CRC" in f for f in m.faults)
    assert elapsed < 1.0, elapsed


def test_stale_replies_are_skipped_by_sequence_number(monkeypatch: pytest.MonkeyPatch) -> None:
    burst = CRLF.join([b"$PT,001,2,0000,+00009.0000,+00009.0000,+00009.0000*F910",  # late, of command 1
                       b"$PT,002,2,0000,+00001.0000,+00001.0000,+00001.0000*85F1",
                       b"$EN,002,2,0001*E7F1"])
    with expected_protocol(monkeypatch, [ID_PAIR, (b"$MS,002,2,1*D888", burst)]) as t:
        m = t.measure(2, 1)
    np.testing.assert_allclose(m.point_mm, [1.0, 1.0, 1.0])
    assert any("stale" in f for f in m.faults)


def test_silence_then_answer_is_a_recorded_retry(monkeypatch: pytest.MonkeyPatch) -> None:
    pairs = [(b"$ID,001*2AB2", None), (b"$ID,002*1AD1", b"$ID,002,A,B,C,D*46DF")]
    with expected_protocol(monkeypatch, pairs) as t:
        assert t.identity == "A B s/n C fw D"


def test_beam_broken_every_time_fails_naming_the_holder(monkeypatch: pytest.MonkeyPatch) -> None:
    beam = [(b"$MS,002,2,5*980C", b"$ER,002,BEAM,holder 2: beam*54F9"),
            (b"$MS,003,2,5*325D", b"$ER,003,BEAM,holder 2: beam*810F"),
            (b"$MS,004,2,5*5589", b"$ER,004,BEAM,holder 2: beam*888F")]
    with expected_protocol(monkeypatch, [ID_PAIR, *beam]) as t:
        with pytest.raises(MeasurementFailed, match="^tracker: holder 2: 0 of 5 valid samples after 3 tries"):
            t.measure(2, 5)


def test_out_of_range_fails_at_once(monkeypatch: pytest.MonkeyPatch) -> None:
    pairs = [ID_PAIR, (b"$MS,002,1,5*C15C", b"$ER,002,RNGE,holder 1: out of range*AB74")]
    with expected_protocol(monkeypatch, pairs) as t:
        with pytest.raises(MeasurementFailed, match="holder 1.*range"):
            t.measure(1, 5)


def test_no_answer_at_connect_is_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    silence = [(b"$ID,001*2AB2", None), (b"$ID,002*1AD1", None), (b"$ID,003*0AF0", None)]
    with pytest.raises(DriverError, match=r"^no answer from tracker on script:// within 0.15 s"):
        with expected_protocol(monkeypatch, silence):
            pass


def test_wrong_port_is_one_line() -> None:
    link = SerialAdapter("/dev/ttyNOSUCH0", timeout_s=0.1)
    with pytest.raises(DriverError, match=r"^cannot open serial port /dev/ttyNOSUCH0: ") as e:
        link.open()
    assert "\n" not in str(e.value)


def test_the_documented_example_exchange_is_valid() -> None:
    doc = (Path(__file__).parents[1] / "docs" / "tracker-protocol.md").read_text()
    lines = [ln for ln in doc.splitlines() if ln.startswith(("> $", "< $"))]
    assert len(lines) >= 10
    for ln in lines:  # `>` host to tracker, `<` tracker to host
        (decode_command if ln[0] == ">" else decode_reply)(ln[2:].encode())
