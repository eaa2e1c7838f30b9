"""Crash-safe MCAP segments: unchunked JSON messages, flush + fsync at every checkpoint, tolerant reading.

mcap 1.x's default writer keeps a 1 MiB chunk in memory, so a crash before finish() would lose all of
it; here every message goes to the file as its own record and each checkpoint (one per visit) is flushed
and fsync'ed. Reading uses the non-seeking reader, which yields every complete record of a cut file and
then raises (EndOfFile, McapError or a bare struct.error): the cut is reported, never fatal.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, Writer

from collector.campaign.records import CHECKPOINT, JSON_SCHEMAS, SCHEMAS, TOPICS, Record

PROFILE = ""
LIBRARY = "localcal"


class SegmentWriter:
    """A subscriber writing records to one new MCAP file (never reopened): `writer(record)`."""

    def __init__(self, path: Path, metadata: dict[str, str] | None = None) -> None:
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
    if head != b"\x89MCAP0\r\n":
        seg.cut = f"{seg.path.name}: not an MCAP file (bad magic)" if head else f"{seg.path.name}: empty file"
        return seg
    try:
        for _schema, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
            seg.records.append(Record(channel.topic, json.loads(message.data), message.log_time))
            seg.complete_bytes = f.tell()
            seg.record_ends.append(seg.complete_bytes)
        seg.finished = True
        seg.complete_bytes = seg.size
    except (McapError, struct.error, EOFError, ValueError, UnicodeDecodeError) as exc:
        kind = type(exc).__name__
        at = "a record boundary" if kind == "EndOfFile" else f"a damaged or partial record ({kind})"
        seg.cut = (f"{seg.path.name}: cut at byte {seg.complete_bytes} of {seg.size} ({at}); "
                   f"{len(seg.records)} complete records kept")
    return seg
