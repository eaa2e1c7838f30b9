"""The tracker's ASCII line protocol (docs/tracker-protocol.md): framing, CRC-16, encode/decode. Pure, no I/O.

A frame is `$TYPE,SEQ,field,...*CCCC` + CR LF: CCCC is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) of the
bytes between `$` and `*`, four upper-case hex digits. Every command carries a sequence number SEQ (000..999)
and every reply echoes it, so a late reply to an earlier command is never taken for the current one.
Numbers have fixed formats (mm with 4 decimals, signed, 11 characters) so that a line that decodes is whole.
"""

from __future__ import annotations

import binascii
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drivers.base import TrackerState

START = b"$"
TERMINATOR = b"\r\n"
MAX_LINE = 256  # longer lines are garbage by definition
SEQ_MOD = 1000
MAX_SAMPLES = 9999  # per MS command (4-digit sample index)
HOLDERS = (1, 2, 3)

# Status / error codes on the wire and what they mean to the campaign.
CODE_TO_STATE = {
    "OK": TrackerState.OK,
    "BEAM": TrackerState.BEAM_BROKEN,
    "NLCK": TrackerState.NOT_LOCKED,
    "RNGE": TrackerState.OUT_OF_RANGE,
    "BUSY": TrackerState.BUSY,
    "ERR": TrackerState.ERROR,
}
STATE_TO_CODE = {v: k for k, v in CODE_TO_STATE.items()}
# Errors about the command itself (not about the instrument's state): resend it.
LINK_ERRORS = ("CRC", "SYNT", "ARG")
ERROR_CODES = (*CODE_TO_STATE.keys(), *LINK_ERRORS)

_FRAME = re.compile(rb"\$([A-Z]{2}(?:,[\x20-\x23\x25-\x29\x2b\x2d-\x7e]*)*)\*([0-9A-F]{4})")
_MM = re.compile(r"[+-]\d{5}\.\d{4}")
_SEQ = re.compile(r"\d{3}")
_IDX = re.compile(r"\d{4}")
_TEMP = re.compile(r"[+-]\d{2}\.\d{2}")
_TEXT_BAD = re.compile(r"[^\x20-\x23\x25-\x29\x2b\x2d-\x7e]")  # no `$` `*` `,` or controls in free text
_MESSAGE_BAD = re.compile(r"[^\x20-\x23\x25-\x29\x2b-\x7e]")  # an ER message (last field) may hold `,`


class FrameError(ValueError):
    """A line that is not a valid frame: never data. The message says why, in a few words."""


def crc16(body: bytes) -> int:
    """CRC-16/CCITT-FALSE of the frame body (binascii does it in C)."""
    return binascii.crc_hqx(body, 0xFFFF)


def frame(fields: Sequence[str]) -> bytes:
    """`$f0,f1,...*CCCC` (no terminator: the transport adds it) for ASCII fields without `,` `*` `$`."""
    body = ",".join(fields).encode("ascii")
    return b"$" + body + b"*%04X" % crc16(body)


def unframe(line: bytes) -> tuple[list[str], bool]:
    """Fields of one received line (terminator already stripped) and whether bytes preceded the `$`.

    Garbage before the frame start is skipped (resync on the last `$`), as NMEA readers do, and reported
    so the caller can record it. Raises FrameError for anything that is not a whole frame with a good CRC.
    """
    if len(line) > MAX_LINE:
        raise FrameError(f"line too long ({len(line)} bytes)")
    start = line.rfind(START)
    if start < 0:
        raise FrameError("no frame start" if line else "empty line")
    m = _FRAME.fullmatch(line, start)
    if m is None:
        raise FrameError("malformed or truncated frame")
    body, crc = m.group(1), int(m.group(2), 16)
    if crc16(body) != crc:
        raise FrameError("checksum mismatch")
    return body.decode("ascii").split(","), start > 0


def clean_text(text: str) -> str:
    """Free text made safe for a field (identity strings, error messages)."""
    return _TEXT_BAD.sub("_", text.encode("ascii", "replace").decode("ascii"))[:120]


def clean_message(text: str) -> str:
    """An error message for the last field of an ER line: like clean_text, but commas are kept (the
    receiver joins everything after the code)."""
    return _MESSAGE_BAD.sub("_", text.encode("ascii", "replace").decode("ascii"))[:160]


def fmt_mm(v: float) -> str:
    if not abs(v) < 1e5:
        raise ValueError(f"coordinate {v} mm outside the protocol's ±99999.9999 mm")
    return f"{v:+011.4f}"


# ---- commands (host -> tracker) -------------------------------------------------------------------------


@dataclass(frozen=True)
class Command:
    name: str  # ID, ST, MS, SS, SX
    seq: int
    args: tuple[str, ...] = ()


COMMANDS = {"ID": 0, "ST": 0, "MS": 2, "SS": 2, "SX": 0}  # name -> number of arguments


def encode_command(name: str, seq: int, *args: int | str) -> bytes:
    if name not in COMMANDS or len(args) != COMMANDS[name]:
        raise ValueError(f"unknown command or wrong argument count: {name} {args}")
    return frame([name, f"{seq % SEQ_MOD:03d}", *(str(a) for a in args)])


def decode_command(line: bytes) -> Command:
    """Parse a received command; FrameError for a bad frame, ValueError (`SYNT`/`ARG`) for a bad command."""
    fields, _ = unframe(line)
    name, rest = fields[0], fields[1:]
    if name not in COMMANDS or not rest or not _SEQ.fullmatch(rest[0]):
        raise ValueError(f"SYNT: unknown command or missing sequence number: {','.join(fields)}")
    if len(rest) - 1 != COMMANDS[name]:
        raise ValueError(f"ARG: {name} takes {COMMANDS[name]} arguments")
    return Command(name, int(rest[0]), tuple(rest[1:]))


def parse_holder_count(cmd: Command, max_count: int) -> tuple[int, int]:
    """(holder, count) of an MS/SS command; ValueError('ARG: ...') when out of range."""
    h, k = cmd.args
    if h not in {str(x) for x in HOLDERS} or not k.isdigit() or not 1 <= int(k) <= max_count:
        raise ValueError(f"ARG: holder must be 1..3 and count 1..{max_count}, got {h},{k}")
    return int(h), int(k)


# ---- replies (tracker -> host) --------------------------------------------------------------------------


@dataclass(frozen=True)
class Identity:
    seq: int
    vendor: str
    model: str
    serial: str
    firmware: str

    @property
    def text(self) -> str:
        return f"{self.vendor} {self.model} s/n {self.serial} fw {self.firmware}"


@dataclass(frozen=True)
class Status:
    seq: int
    state: TrackerState
    temperature_c: float


@dataclass(frozen=True)
class Point:
    seq: int
    holder: int
    index: int
    xyz_mm: tuple[float, float, float]


@dataclass(frozen=True)
class End:
    seq: int
    holder: int
    count: int


@dataclass(frozen=True)
class Ack:
    seq: int
    what: str


@dataclass(frozen=True)
class Error:
    seq: int
    code: str  # one of ERROR_CODES
    message: str

    @property
    def state(self) -> TrackerState | None:
        """The instrument state this error reports, None for a link error (bad command)."""
        return CODE_TO_STATE.get(self.code)


Reply = Identity | Status | Point | End | Ack | Error


def encode_identity(seq: int, vendor: str, model: str, serial: str, firmware: str) -> bytes:
    return frame(["ID", f"{seq:03d}", *(clean_text(s) for s in (vendor, model, serial, firmware))])


def encode_status(seq: int, state: TrackerState, temperature_c: float) -> bytes:
    return frame(["ST", f"{seq:03d}", STATE_TO_CODE[state], f"{temperature_c:+06.2f}"])


def encode_point(seq: int, holder: int, index: int, xyz_mm: np.ndarray) -> bytes:
    return frame(["PT", f"{seq:03d}", str(holder), f"{index:04d}", *(fmt_mm(float(v)) for v in xyz_mm)])


def encode_points(seq: int, holder: int, start: int, xyz_mm: np.ndarray) -> list[bytes]:
    """One PT frame per row of xyz_mm (n,3), indices start, start+1, ..."""
    return [encode_point(seq, holder, (start + i) % (MAX_SAMPLES + 1), p) for i, p in enumerate(xyz_mm)]


def encode_end(seq: int, holder: int, count: int) -> bytes:
    return frame(["EN", f"{seq:03d}", str(holder), f"{count:04d}"])


def encode_ack(seq: int, what: str) -> bytes:
    return frame(["OK", f"{seq:03d}", what])


def encode_error(seq: int | None, code: str, message: str) -> bytes:
    if code not in ERROR_CODES:
        raise ValueError(f"unknown error code {code}")
    return frame(["ER", "---" if seq is None else f"{seq:03d}", code, clean_message(message)])


def _want(ok: bool, what: str) -> None:
    if not ok:
        raise FrameError(f"bad {what} field")


def decode_reply(line: bytes) -> tuple[Reply, bool]:
    """One reply line -> (message, had leading garbage). FrameError if the line is not a well-formed reply.

    Every field is checked against its fixed format, so a frame whose CRC happens to match but whose
    content is not what the protocol allows is still rejected.
    """
    fields, garbage = unframe(line)
    kind, rest = fields[0], fields[1:]
    _want(bool(rest) and (bool(_SEQ.fullmatch(rest[0])) or (kind == "ER" and rest[0] == "---")), "sequence")
    seq = int(rest[0]) if rest[0].isdigit() else -1
    rest = rest[1:]
    n = len(rest)
    if kind == "PT":
        _want(n == 5 and rest[0] in ("1", "2", "3") and bool(_IDX.fullmatch(rest[1])), "point")
        _want(all(_MM.fullmatch(v) for v in rest[2:]), "coordinate")
        x, y, z = (float(v) for v in rest[2:])
        return Point(seq, int(rest[0]), int(rest[1]), (x, y, z)), garbage
    if kind == "EN":
        _want(n == 2 and rest[0] in ("1", "2", "3") and bool(_IDX.fullmatch(rest[1])), "end")
        return End(seq, int(rest[0]), int(rest[1])), garbage
    if kind == "ST":
        _want(n == 2 and rest[0] in CODE_TO_STATE and bool(_TEMP.fullmatch(rest[1])), "status")
        return Status(seq, CODE_TO_STATE[rest[0]], float(rest[1])), garbage
    if kind == "ID":
        _want(n == 4, "identity")
        return Identity(seq, *rest), garbage
    if kind == "OK":
        _want(n == 1, "ack")
        return Ack(seq, rest[0]), garbage
    if kind == "ER":
        _want(n >= 2 and rest[0] in ERROR_CODES, "error")
        return Error(seq, rest[0], ",".join(rest[1:])), garbage
    raise FrameError(f"unknown reply type {kind!r}")


# One sample line on the wire (PT frame + CR LF): its byte count sets how many samples a link can carry.
POINT_LINE_BYTES = len(encode_point(0, 1, 0, np.zeros(3))) + len(TERMINATOR)
