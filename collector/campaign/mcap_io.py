"""Crash-safe MCAP segments: unchunked JSON messages, flush + fsync at every checkpoint, tolerant reading.

mcap 1.x's default writer keeps a 1 MiB chunk in memory, so a crash before finish() would lose all of
it; here every message goes to the file as its own record and each checkpoint (one per visit) is flushed
and fsync'ed. Reading uses the non-seeking reader, which yields every complete record of a cut file and
then raises (EndOfFile, McapError or a bare struct.error): the cut is reported, never fatal.

A cut file has no summary, footer nor closing magic, so standard (indexed) readers refuse it outright;
repair_segment rewrites its complete records into a finished file, checks that a standard reader gives
back exactly the messages the tolerant read found, and only then swaps it in (the torn original sits
beside it as NAME.torn until the swapped-in file has been checked again).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from collector.campaign.records import (
    CHECKPOINT,
    JSON_SCHEMAS,
    SCHEMAS,
    TOPICS,
    Record,
    static_frames,
    tracker_in_base,
)

if TYPE_CHECKING:
    from calib.plan import Plan

PROFILE = ""
LIBRARY = "localcal"
MAGIC = b"\x89MCAP0\r\n"
TORN, REPAIRING = ".torn", ".repair"  # suffixes of a segment's repair files
_READ_ERRORS = (McapError, struct.error, EOFError, ValueError, UnicodeDecodeError)


class SegmentWriter:
    """A subscriber writing records to one new MCAP file (never reopened): `writer(record)`.

    plan: its tracker pose (calib.plan extra, see records.tracker_in_base) is published as the static
    base -> tracker transform at the start of the segment; calibration_mm: the session's calibrated X
    (flange -> plate frame, (4, 4) mm), published as flange -> plate_calibrated. With both, the /tf of
    the segment is one tree holding flange, tracker and plate.
    """

    def __init__(self, path: Path, metadata: dict[str, str] | None = None, *, plan: Plan | None = None,
                 calibration_mm: np.ndarray | None = None) -> None:
        self.path = Path(path)
        self._f = open(self.path, "xb")  # noqa: SIM115 - closed in close(); 'x': never reopen a segment
        self._w = Writer(self._f, use_chunking=False, compression=CompressionType.NONE)
        self._w.start(profile=PROFILE, library=LIBRARY)
        self._channels: dict[str, int] = {}
        for topic in TOPICS:
            sid = self._w.register_schema(SCHEMAS[topic], "jsonschema",
                                          json.dumps(JSON_SCHEMAS[topic]).encode())
            self._channels[topic] = self._w.register_channel(topic, "json", sid)
        if metadata:
            self._w.add_metadata("localcal.segment", {k: str(v) for k, v in metadata.items()})
        self._seq = 0
        now = time.time_ns()
        tracker = tracker_in_base(plan.extra) if plan is not None else None
        for tf in static_frames(tracker, calibration_mm, now):
            self(Record("/tf", tf, now))
        self.sync()

    def __call__(self, record: Record) -> None:
        if record.topic == CHECKPOINT:
            self.sync()
            return
        self._seq += 1
        data = json.dumps(record.data, allow_nan=False).encode()
        with _signals_deferred():  # Ctrl-C / SIGTERM between two writes would leave half a record mid-file
            self._w.add_message(self._channels[record.topic], record.time_ns, data, record.time_ns, self._seq)

    def sync(self) -> None:
        """Everything written so far survives a kill -9 or a power cut."""
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        """Finish the file (summary, footer) and close it; safe to call twice."""
        if self._f.closed:
            return
        try:
            self._w.finish()
            self.sync()
        finally:
            self._f.close()


_DEFERRED = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP}


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """Hold SIGINT / SIGTERM / SIGHUP for the duration of one record write (delivered right after)."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, _DEFERRED)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


@dataclass
class Segment:
    """What one segment file holds: its records in file order, and where and why reading stopped."""

    path: Path
    records: list[Record] = field(default_factory=list)
    size: int = 0
    complete_bytes: int = 0  # end of the last complete record
    finished: bool = False  # the writer closed the file properly (summary and footer present)
    record_ends: list[int] = field(default_factory=list)  # byte offset after each message record
    cut: str = ""  # what was cut and where, "" for a finished file


def read_segment(path: Path) -> Segment:
    """Every complete record of a segment file, even a truncated or half-written one."""
    path = Path(path)
    with open(path, "rb") as f:
        return read_stream(f, path, path.stat().st_size)


def read_stream(f: BinaryIO, path: Path, size: int) -> Segment:
    """read_segment on an open binary stream of `size` bytes (a file, or io.BytesIO in tests)."""
    seg = Segment(Path(path), size=size)
    head = f.read(8)
    f.seek(0)
    if head != MAGIC:
        seg.cut = f"{seg.path.name}: not an MCAP file (bad magic)" if head else f"{seg.path.name}: empty file"
        return seg
    try:
        for _schema, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
            seg.records.append(Record(channel.topic, json.loads(message.data), message.log_time))
            seg.complete_bytes = f.tell()
            seg.record_ends.append(seg.complete_bytes)
        seg.finished = True
        seg.complete_bytes = seg.size
    except _READ_ERRORS as exc:
        kind = type(exc).__name__
        at = "a record boundary" if kind == "EndOfFile" else f"a damaged or partial record ({kind})"
        seg.cut = (f"{seg.path.name}: cut at byte {seg.complete_bytes} of {seg.size} ({at}); "
                   f"{len(seg.records)} complete records kept")
    return seg


# ---- complete files and the repair of torn ones ------------------------------------------------------
MessageKey = tuple[str, int, int, int, bytes]  # topic, log_time, publish_time, sequence, data


def standard_messages(path: Path) -> list[MessageKey]:
    """Every message as a standard reader (mcap.reader.make_reader, indexed) reads it; raises if it cannot
    (McapError, struct.error ...) or the file lacks its summary, footer or closing magic."""
    with open(path, "rb") as f:
        f.seek(-len(MAGIC), os.SEEK_END)
        if f.read() != MAGIC:
            raise McapError(f"{Path(path).name}: no closing magic")
        f.seek(0)
        reader = make_reader(f)
        if reader.get_summary() is None:
            raise McapError(f"{Path(path).name}: no summary section")
        return [(c.topic, m.log_time, m.publish_time, m.sequence, bytes(m.data))
                for _s, c, m in reader.iter_messages(log_time_order=False)]


def incomplete(path: Path) -> str:
    """Why a standard reader cannot read a segment whole ("" for a complete MCAP file)."""
    try:
        if Path(path).stat().st_size < 2 * len(MAGIC):
            return "too short for an MCAP file"
        standard_messages(path)
    except (OSError, *_READ_ERRORS) as exc:
        return f"{type(exc).__name__}: {' '.join(str(exc).split())}"[:200]
    return ""


@dataclass
class _Readable:
    """The complete records of a (torn) MCAP file, in file order, and where the last one ends."""

    header: Header | None = None
    records: list = field(default_factory=list)  # Schema | Channel | Message | Metadata | Attachment
    end: int = 0

    def messages(self) -> list[MessageKey]:
        topics = {r.id: r.topic for r in self.records if isinstance(r, Channel)}
        return [(topics[r.channel_id], r.log_time, r.publish_time, r.sequence, bytes(r.data))
                for r in self.records if isinstance(r, Message)]


def _readable(path: Path) -> _Readable:
    out = _Readable()
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            return out
        out.end = f.tell()
        f.seek(0)
        try:
            for r in StreamReader(f).records:
                if isinstance(r, Header):
                    out.header = r
                elif isinstance(r, (Schema, Channel, Message, Metadata, Attachment)):
                    out.records.append(r)
                out.end = f.tell()
        except _READ_ERRORS:
            pass
    return out


def _write_complete(path: Path, got: _Readable) -> None:
    """A new finished MCAP file holding the records of `got` (ids remapped, times and sequences kept)."""
    with open(path, "xb") as f:
        w = Writer(f, use_chunking=False, compression=CompressionType.NONE)
        h = got.header
        w.start(profile=h.profile if h else PROFILE, library=h.library if h else LIBRARY)
        schema_ids: dict[int, int] = {0: 0}
        channel_ids: dict[int, int] = {}
        for r in got.records:
            if isinstance(r, Schema):
                schema_ids[r.id] = w.register_schema(r.name, r.encoding, r.data)
            elif isinstance(r, Channel):
                channel_ids[r.id] = w.register_channel(r.topic, r.message_encoding,
                                                       schema_ids.get(r.schema_id, 0), dict(r.metadata))
            elif isinstance(r, Message) and r.channel_id in channel_ids:
                w.add_message(channel_ids[r.channel_id], r.log_time, r.data, r.publish_time, r.sequence)
            elif isinstance(r, Metadata):
                w.add_metadata(r.name, dict(r.metadata))
            elif isinstance(r, Attachment):
                w.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)
        w.finish()
        f.flush()
        os.fsync(f.fileno())


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class RepairFailed(Exception):
    """The rewritten segment did not read back as the original's messages: nothing was replaced."""


def repair_segment(path: Path) -> dict | None:
    """Make a torn segment a complete MCAP file holding every message it held; None if nothing to do.

    Safe at every instant against a crash of its own: the segment's name always holds either the torn
    original or a verified repair; a leftover NAME.repair is a scratch file, a leftover NAME.torn beside a
    complete segment is checked against it and removed. Returns {file, messages_kept, bytes_cut, ...}.
    A file that is not MCAP at all (foreign bytes) is left alone: None, `incomplete` reports it.
    """
    path = Path(path)
    torn, scratch = path.with_name(path.name + TORN), path.with_name(path.name + REPAIRING)
    scratch.unlink(missing_ok=True)
    if torn.exists():
        if not incomplete(path):  # a repair swapped in, its last check interrupted: check again
            return _finish(path, torn, _readable(torn), torn.stat().st_size, resumed=True)
        if os.path.samefile(torn, path) or torn.read_bytes() == path.read_bytes():
            torn.unlink()
        else:
            raise RepairFailed(f"{torn.name} and {path.name} differ and neither is complete; look at them")
    if not incomplete(path):
        return None
    head = path.read_bytes()[:len(MAGIC)]
    if not MAGIC.startswith(head):
        return None  # not a torn MCAP file: not ours to rewrite
    got = _readable(path)
    size = path.stat().st_size
    _write_complete(scratch, got)
    want = got.messages()
    if standard_messages(scratch) != want:
        scratch.unlink()
        raise RepairFailed(f"{path.name}: the rewritten file does not read back the same messages")
    os.link(path, torn)  # the torn bytes stay reachable under NAME.torn until the end
    os.replace(scratch, path)
    _fsync_dir(path.parent)
    return _finish(path, torn, got, size)


def _finish(path: Path, torn: Path, got: _Readable, size: int, resumed: bool = False) -> dict:
    want = got.messages()
    if standard_messages(path) != want:
        raise RepairFailed(f"{path.name}: the repaired file does not read back the messages of {torn.name}")
    torn.unlink()
    _fsync_dir(path.parent)
    return {"file": path.name, "messages_kept": len(want), "bytes_cut": size - got.end,
            "bytes_before": size, "bytes_after": path.stat().st_size, "resumed": resumed}
