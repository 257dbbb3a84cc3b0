"""Storage faults: a full disk (or any write error) ends the recorder cleanly, in one line.

Rerun's file sink writes from its own thread and reports a failed write only on stderr,
after which the file is cut mid-message; summary.json, written last, would then fail too.
So the recorder watches its directory instead of waiting for an error:

  * at start it sets a reserve aside (a file of `reserve` bytes, `.toatrack-reserve`),
    released at the end for the last writes: the rows still buffered, the file's footer,
    summary.json, and the runner's launch.json;
  * every loop round (at most 4 times a second) it reads the free space (statvfs): below
    `low_water` plus what the footer will take, it stops recording;
  * when rows were sent but the file has not grown for `stall_s`, it writes a small probe
    file: a read-only file system, a quota, an I/O error show there, with their errno.

Either way the recorder stops taking messages, closes the file (complete up to that
epoch), writes summary.json (its `recording` block names the epochs missing and why) and
exits with EXIT_STORAGE after one line naming the cause; the runner does not restart it
(a restart would meet the same disk) and ends the run.
"""

from __future__ import annotations

import errno
import os
import time
from pathlib import Path

# sysexits.h EX_IOERR: "an error occurred while doing I/O on some file". The recorder's exit
# status after a storage fault; launch's runner does not restart a recorder that exits so.
EXIT_STORAGE = 74
RESERVE_NAME = ".toatrack-reserve"
RESERVE_BYTES = 256 * 1024
LOW_WATER_BYTES = 128 * 1024
FOOTER_BYTES_PER_CHUNK = 160  # the footer's manifest holds a few fields per chunk
CHECK_EVERY_S = 0.25
STALL_S = 10.0  # rows sent and the file not grown for this long: probe the directory


class StorageError(Exception):
    """A write error that ends the recording, with its errno name and the path."""

    def __init__(self, code: int, path: Path | str, detail: str = "") -> None:
        self.code = int(code)
        self.path = str(path)
        self.detail = detail
        super().__init__(self.line())

    @property
    def name(self) -> str:
        return errno.errorcode.get(self.code, f"errno {self.code}")

    def line(self) -> str:
        why = os.strerror(self.code) if self.code else "write error"
        extra = f"; {self.detail}" if self.detail else ""
        return f"{why} ({self.name}) writing {self.path}{extra}"

    def as_dict(self, epoch: int) -> dict:
        return {"error": self.name, "detail": self.line(), "path": self.path,
                "epoch": int(epoch)}


def from_os_error(exc: OSError, path: Path | str, detail: str = "") -> StorageError:
    return StorageError(exc.errno or errno.EIO, exc.filename or path, detail)


class StorageGuard:
    """Keeps the run directory writable to the end (see the module doc)."""

    def __init__(self, directory: Path | str, *, reserve: int = RESERVE_BYTES,
                 low_water: int = LOW_WATER_BYTES, stall_s: float = STALL_S) -> None:
        self.directory = Path(directory)
        self.reserve = max(0, int(reserve))
        self.low_water = max(0, int(low_water))
        self.stall_s = float(stall_s)
        self.reserve_path = self.directory / RESERVE_NAME
        self._next_check = 0.0
        self._grown: tuple[int, int, float] | None = None  # (rows, size, since)
        self.fault: StorageError | None = None

    def start(self) -> None:
        """Set the reserve aside; StorageError if even that cannot be written."""
        if self.reserve <= 0:
            return
        try:
            fd = os.open(self.reserve_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            try:
                _allocate(fd, self.reserve)
            finally:
                os.close(fd)
        except OSError as exc:
            self.release()
            raise from_os_error(exc, self.reserve_path, "setting the write reserve aside"
                                ) from None

    def release(self) -> None:
        """Give the reserve back (for the last writes). Idempotent."""
        try:
            self.reserve_path.unlink(missing_ok=True)
        except OSError:
            pass

    def free_bytes(self) -> int | None:
        try:
            st = os.statvfs(self.directory)
        except OSError:
            return None
        return int(st.f_bavail) * int(st.f_frsize)

    def check(self, file: Path | str | None = None, rows_sent: int = 0, chunks: int = 0,
              now: float | None = None) -> StorageError | None:
        """A StorageError when recording must stop (also kept in `fault`), else None.
        Throttled to CHECK_EVERY_S; `chunks` sent so far size the footer still to come."""
        if self.fault is not None:
            return self.fault
        now = time.monotonic() if now is None else now
        if now < self._next_check:
            return None
        self._next_check = now + CHECK_EVERY_S
        free = self.free_bytes()
        need = self.low_water + FOOTER_BYTES_PER_CHUNK * max(0, int(chunks))
        if free is not None and free < need:
            self.fault = StorageError(
                errno.ENOSPC, file or self.directory,
                f"{free // 1024} KiB free, below the {need // 1024} KiB the end of the "
                "recording needs")
            return self.fault
        if file is not None:
            self.fault = self._watch_growth(Path(file), rows_sent, now)
        return self.fault

    def _watch_growth(self, file: Path, rows_sent: int, now: float) -> StorageError | None:
        try:
            size = file.stat().st_size
        except OSError as exc:
            return from_os_error(exc, file, "the recording file is gone")
        last = self._grown
        if last is None or size != last[1] or rows_sent == last[0]:
            self._grown = (rows_sent, size, now)
            return None
        if now - last[2] < self.stall_s:
            return None
        self._grown = (rows_sent, size, now)
        return self.probe(f"the recording stopped growing for {now - last[2]:.0f} s")

    def probe(self, detail: str = "") -> StorageError | None:
        """Write and remove a small file in the directory: the error it meets, if any."""
        path = self.directory / ".toatrack-probe"
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            try:
                os.write(fd, b"\0" * 4096)
                os.fsync(fd)
            finally:
                os.close(fd)
            path.unlink()
        except OSError as exc:
            try:
                path.unlink(missing_ok=True)
            except OSError:
                pass
            return from_os_error(exc, path, detail)
        return None


def _allocate(fd: int, size: int) -> None:
    """Really reserve `size` bytes (fallocate where the file system has it, else zeros)."""
    try:
        os.posix_fallocate(fd, 0, size)
        return
    except OSError as exc:
        if exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
            raise
    block = b"\0" * 65536
    left = size
    while left > 0:
        left -= os.write(fd, block[:left])
    os.fsync(fd)
