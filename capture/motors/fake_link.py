"""The fake controller's end of the wire: a pseudo-terminal behind a path that stays.

The path handed out is a symlink in a temp dir that follows the current /dev/pts/N, so an
unplug (the pty closes) and a replug (a new pty) look like a USB device vanishing and coming back
at one path. Frames to the host wait in a bounded TX buffer (frames beyond it are dropped,
counted); garbage injected goes out before the next frame.
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
import tty


class PtyLink:
    """Not thread-safe: the controller calls it under its own lock."""

    def __init__(self, tx_buffer_bytes: int, stats: dict) -> None:
        self.tx_buffer_bytes = int(tx_buffer_bytes)
        self.stats = stats                     # the controller's counters: frames, garbage_bytes, tx_overflow
        self._dir = tempfile.mkdtemp(prefix="tdcr-fake-ctrl-")
        self.port = os.path.join(self._dir, "ttyTDCR0")
        self.master: int | None = None
        self._slave: int | None = None
        self.wake_r, self._wake_w = os.pipe()
        self.out = bytearray()                 # frames not yet written to the pty
        self.garbage = bytearray()             # bytes to put on the wire before the next frame

    @property
    def connected(self) -> bool:
        return self.master is not None

    def open(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)                  # no echo, no line discipline: 0x00 and 0x0d pass
        os.set_blocking(master, False)
        self.master, self._slave = master, slave
        tmp = self.port + ".tmp"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.port)
        self.out.clear()

    def close(self) -> None:
        if os.path.lexists(self.port):
            os.unlink(self.port)
        for fd in (self.master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self.master = self._slave = None
        self.out.clear()

    def shutdown(self) -> None:
        """Closed for good: the pty, the wake pipe and the temp dir."""
        self.close()
        for fd in (self.wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self.wake_r = self._wake_w = -1
        shutil.rmtree(self._dir, ignore_errors=True)

    def wake(self) -> None:
        """Wake the emulator's select (another thread changed its state)."""
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def drain_wake(self) -> None:
        os.read(self.wake_r, 4096)

    def write(self, frame: bytes) -> bool:
        """Queue one frame (after any injected garbage); False: the TX buffer is full, dropped."""
        if self.garbage:
            self.out += self.garbage
            self.stats["garbage_bytes"] += len(self.garbage)
            self.garbage.clear()
        if len(self.out) + len(frame) > self.tx_buffer_bytes:
            self.stats["tx_overflow"] += 1
            return False
        self.out += frame
        self.stats["frames"] += 1
        return True

    def fits(self, nbytes: int) -> bool:
        return len(self.out) + nbytes <= self.tx_buffer_bytes

    def flush(self) -> None:
        if not self.out or self.master is None:
            return
        try:
            n = os.write(self.master, self.out)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno in (errno.EIO, errno.EAGAIN):
                return
            raise
        del self.out[:n]

    def read(self) -> bytes:
        """What the host wrote (b"" if nothing, or no process holds the slave open)."""
        try:
            return os.read(self.master, 4096) if self.master is not None else b""
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno == errno.EIO:     # no process holds the slave open: nothing to read
                return b""
            raise
