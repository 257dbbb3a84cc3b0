"""A reader of the Crazyflie SD-card event log (the UTIL dataset's raw flight logs).

Written from the format's description and from reading the bytes (little-endian):

    u8   magic 0xBC
    u16  version (2: a CRC32 of every byte before it ends the file)
    u16  number of event types
    per type:  u16 id, NUL-terminated name, u16 number of variables,
               that many NUL-terminated "name(type)" strings (type: one struct code,
               B b H h I i Q q f d)
    records:   u16 id, u64 timestamp (microseconds, on-board clock), the packed payload
    u32  CRC32 (zlib's) of everything before it (version 2)

Any defect is a `EventLogError` whose message is one line saying what and where (the CLI
prints it and exits 2): wrong magic, unsupported version, truncated header or record, a
record of an undeclared event id, a CRC mismatch, a bad variable declaration.
"""

from __future__ import annotations

import re
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

MAGIC = 0xBC
VERSIONS = (1, 2)  # 1: no CRC (the layout is otherwise the same)
TYPE_CODES = "BbHhIiQqfd"
_NP = {"B": np.uint8, "b": np.int8, "H": np.uint16, "h": np.int16, "I": np.uint32,
       "i": np.int32, "Q": np.uint64, "q": np.int64, "f": np.float32, "d": np.float64}
_VAR = re.compile(r"^(?P<name>[^()]+)\((?P<code>.)\)$")
_HEAD = struct.Struct("<HQ")  # record id, timestamp


class EventLogError(ValueError):
    """A log that cannot be read; the message is one line."""


@dataclass(frozen=True)
class EventType:
    """One declared event: its id, name and variables (name, struct code)."""

    id: int
    name: str
    variables: tuple[tuple[str, str], ...]

    @property
    def payload(self) -> struct.Struct:
        return struct.Struct("<" + "".join(c for _, c in self.variables))


@dataclass
class EventLog:
    """Every record of a log, by event name: {"timestamp": uint64 us, variable: array}."""

    version: int
    types: dict[int, EventType]
    events: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    crc: int | None = None

    def event(self, name: str) -> dict[str, np.ndarray]:
        """The columns of event `name` (empty arrays if it has no record)."""
        for t in self.types.values():
            if t.name == name:
                return self.events.get(name) or _empty(t)
        raise EventLogError(f"no event {name!r} declared in this log "
                            f"(declared: {', '.join(sorted(t.name for t in self.types.values()))})")


def _empty(t: EventType) -> dict[str, np.ndarray]:
    out = {"timestamp": np.zeros(0, np.uint64)}
    for n, c in t.variables:
        out[n] = np.zeros(0, _NP[c])
    return out


def _cstring(buf: bytes, pos: int, what: str) -> tuple[str, int]:
    end = buf.find(b"\0", pos)
    if end < 0:
        raise EventLogError(f"truncated header: {what} at byte {pos} has no NUL terminator")
    try:
        return buf[pos:end].decode("ascii"), end + 1
    except UnicodeDecodeError:
        raise EventLogError(f"bad header: {what} at byte {pos} is not ASCII") from None


def _u16(buf: bytes, pos: int, what: str) -> tuple[int, int]:
    if pos + 2 > len(buf):
        raise EventLogError(f"truncated header: {what} at byte {pos}")
    return int.from_bytes(buf[pos:pos + 2], "little"), pos + 2


def _header(buf: bytes) -> tuple[int, dict[int, EventType], int]:
    if not buf:
        raise EventLogError("empty file (an event log starts with 0xBC)")
    if buf[0] != MAGIC:
        raise EventLogError(f"wrong magic 0x{buf[0]:02X} (an event log starts with 0xBC)")
    version, pos = _u16(buf, 1, "version")
    if version not in VERSIONS:
        raise EventLogError(f"unsupported event-log version {version} (known: "
                            f"{', '.join(map(str, VERSIONS))})")
    n, pos = _u16(buf, pos, "number of event types")
    types: dict[int, EventType] = {}
    for _ in range(n):
        tid, pos = _u16(buf, pos, "event id")
        name, pos = _cstring(buf, pos, f"name of event {tid}")
        nv, pos = _u16(buf, pos, f"variable count of {name}")
        variables = []
        for _k in range(nv):
            text, pos = _cstring(buf, pos, f"a variable of {name}")
            m = _VAR.match(text)
            if m is None or m["code"] not in TYPE_CODES:
                raise EventLogError(f"bad variable {text!r} of event {name} (want "
                                    f"name(type), type one of {TYPE_CODES})")
            variables.append((m["name"], m["code"]))
        if tid in types:
            raise EventLogError(f"event id {tid} declared twice ({types[tid].name}, {name})")
        types[tid] = EventType(tid, name, tuple(variables))
    return version, types, pos


def parse_eventlog(buf: bytes, source: str = "log") -> EventLog:
    """Decode a whole log held in memory (see the module docstring)."""
    version, types, pos = _header(buf)
    end = len(buf)
    crc = None
    if version >= 2:
        if end - pos < 4:
            raise EventLogError(f"{source}: truncated: no room for the CRC32 after the header")
        end -= 4
        crc = int.from_bytes(buf[end:], "little")
        actual = zlib.crc32(memoryview(buf)[:end])
        if actual != crc:
            raise EventLogError(f"{source}: CRC mismatch (stored 0x{crc:08X}, computed "
                                f"0x{actual:08X}): the file is damaged or truncated")
    log = EventLog(version=version, types=types, crc=crc)
    if pos >= end:
        return log
    starts, tids = _record_starts(buf, pos, end, types, source)
    a = np.frombuffer(buf, np.uint8, count=end)
    for tid, t in types.items():
        at = starts[tids == tid]
        if at.size == 0:
            continue
        cols = {"timestamp": _gather(a, at + 2, np.dtype("<u8"))}
        off = at + _HEAD.size
        for n, c in t.variables:
            dt = np.dtype(_NP[c]).newbyteorder("<")
            cols[n] = _gather(a, off, dt).astype(_NP[c])
            off = off + dt.itemsize
        log.events[t.name] = cols
    return log


def _gather(a: np.ndarray, at: np.ndarray, dt: np.dtype) -> np.ndarray:
    """The values of type `dt` stored at byte offsets `at` of `a`."""
    idx = at[:, None] + np.arange(dt.itemsize)[None, :]
    return np.ascontiguousarray(a[idx]).view(dt).ravel()


def _record_starts(buf: bytes, pos: int, end: int, types: dict[int, EventType],
                   source: str) -> tuple[np.ndarray, np.ndarray]:
    """Byte offsets and ids of every record in buf[pos:end] (a record's length depends
    only on its id: the walk is the only per-record Python step)."""
    hsize = _HEAD.size
    size = {tid: hsize + t.payload.size for tid, t in types.items()}
    starts: list[int] = []
    tids: list[int] = []
    add_s, add_t = starts.append, tids.append
    p = pos
    last = end - hsize
    get = size.get
    while p <= last:
        tid = buf[p] | (buf[p + 1] << 8)
        n = get(tid)
        if n is None:
            raise EventLogError(f"{source}: unknown event id {tid} at byte {p} (declared: "
                                f"{', '.join(str(i) for i in sorted(types))})")
        add_s(p)
        add_t(tid)
        p += n
    if p < end:
        raise EventLogError(f"{source}: truncated record header at byte {p} "
                            f"({end - p} of {hsize} bytes)")
    if p > end:
        t = types[tids[-1]]
        q = starts[-1]
        raise EventLogError(f"{source}: truncated {t.name} record at byte {q} "
                            f"({end - q - hsize} of {t.payload.size} payload bytes)")
    return np.asarray(starts, np.int64), np.asarray(tids, np.int64)


def read_eventlog(path: str | Path) -> EventLog:
    """Decode the log at `path`; EventLogError (one line, naming the file) if it is bad."""
    p = Path(path)
    try:
        buf = p.read_bytes()
    except OSError as exc:
        raise EventLogError(f"{p}: cannot read: {exc.strerror or exc}") from None
    try:
        return parse_eventlog(buf, str(p))
    except EventLogError as exc:
        text = str(exc)
        raise EventLogError(text if text.startswith(str(p)) else f"{p}: {text}") from None
