"""The serial port under the motor controller's driver: one open pyserial port, read and written
the fast way on a POSIX port (one wait and one os.read a burst, one os.write a frame), pyserial's
own calls on any other (URLs)."""

from __future__ import annotations

import errno
import os
import select
import threading

import serial

try:
    from serial.serialposix import Serial as _PosixSerial
except ImportError:                          # not a POSIX host: pyserial's read everywhere
    _PosixSerial = None


_RETRY_ERRNOS = (errno.EAGAIN, errno.EALREADY, errno.EWOULDBLOCK, errno.EINPROGRESS, errno.EINTR)


class PortPoll:
    """An epoll holding a POSIX port's fd and pyserial's cancel pipe for as long as the port is
    open: the reader waits on it 500 times a second, and select() would register and unregister
    both fds at every wait. `poll` answers as select's readable list."""

    def __init__(self, ser: serial.SerialBase) -> None:
        self.ser = ser
        self._ep = select.epoll()
        try:
            self._ep.register(ser.fd, select.EPOLLIN)
            abort = getattr(ser, "pipe_abort_read_r", None)
            if abort is not None:
                self._ep.register(abort, select.EPOLLIN)
        except OSError:
            self._ep.close()
            raise

    @classmethod
    def of(cls, ser: serial.SerialBase) -> "PortPoll | None":
        """One for an open POSIX port where the OS has epoll, else None (select is used)."""
        if _PosixSerial is None or not isinstance(ser, _PosixSerial) or not hasattr(select, "epoll") \
                or getattr(ser, "fd", None) is None:
            return None
        return cls(ser)

    def poll(self, timeout_s: float) -> list[int]:
        return [fd for fd, _ in self._ep.poll(timeout_s)]   # IN, or HUP/ERR: read() says which

    def close(self) -> None:
        self._ep.close()


def read_available(ser: serial.SerialBase, timeout_s: float, poll: PortPoll | None = None) -> bytes:
    """What the port holds, waiting up to timeout_s for the first byte.

    pyserial's `read(max(1, in_waiting))` wakes on the first byte of a burst, returns that one
    (a frame's leading delimiter) and needs a second pass for the rest: an ioctl, two selects and
    its Timeout bookkeeping per burst. On a POSIX port this is one wait (on `poll`, the port's
    PortPoll, else select) and one os.read, with pyserial's error semantics (no data after
    readiness = disconnected); other ports (URLs) keep pyserial's read."""
    fd = ser.fd if _PosixSerial is not None and isinstance(ser, _PosixSerial) else None
    if fd is None:                           # also a closed port: pyserial raises PortNotOpenError
        return ser.read(max(1, ser.in_waiting))
    abort = getattr(ser, "pipe_abort_read_r", None)
    try:
        if poll is not None and poll.ser is ser:
            ready = poll.poll(timeout_s)
        else:
            ready, _, _ = select.select([fd] if abort is None else [fd, abort], [], [], timeout_s)
        if not ready:
            return b""
        if abort is not None and abort in ready:    # cancel_read()
            os.read(abort, 1000)
            return b""
        data = os.read(fd, 65536)
    except OSError as exc:
        if exc.errno in _RETRY_ERRNOS:
            return b""
        raise serial.SerialException(f"read failed: {exc}") from exc
    except ValueError as exc:                # the poll closed under us (port closed)
        raise serial.SerialException(f"read failed: {exc}") from exc
    if not data:
        raise serial.SerialException("device reports readiness to read but returned no data "
                                     "(device disconnected or multiple access on port?)")
    return data


def write_all(ser: serial.SerialBase, data: bytes) -> None:
    """ser.write(data) for a frame. On a POSIX port (opened non-blocking by pyserial) one
    os.write takes a frame whole whenever the link's buffer has room, without pyserial's
    Timeout objects and its select after every write; a partial or refused write hands the rest
    to pyserial's write, which waits within write_timeout and raises as it always did."""
    fd = ser.fd if _PosixSerial is not None and isinstance(ser, _PosixSerial) else None
    if fd is None:                           # not POSIX, or closed: pyserial raises PortNotOpenError
        ser.write(data)
        return
    try:
        n = os.write(fd, data)
    except OSError as exc:
        if exc.errno not in _RETRY_ERRNOS:
            raise serial.SerialException(f"write failed: {exc}") from exc
        n = 0
    if n < len(data):
        ser.write(data[n:])


class SerialPort:
    """An open port; `read` waits up to read_timeout_s for what the port holds, `write` sends a
    frame whole (thread-safe: the reader and the command threads write)."""

    def __init__(self, url: str, baudrate: int, read_timeout_s: float) -> None:
        ser = serial.serial_for_url(url, baudrate=baudrate, timeout=read_timeout_s, write_timeout=1.0)
        try:
            ser.reset_input_buffer()
        except (serial.SerialException, OSError, AttributeError):
            pass
        try:
            self._poll = PortPoll.of(ser)
        except OSError:                      # no epoll for this fd: select it is
            self._poll = None
        self.ser = ser
        self.read_timeout_s = read_timeout_s
        self._wlock = threading.Lock()

    def read(self) -> bytes:
        return read_available(self.ser, self.read_timeout_s, self._poll)

    def write(self, data: bytes) -> None:
        with self._wlock:
            write_all(self.ser, data)

    def close(self) -> None:
        poll, self._poll = self._poll, None
        if poll is not None:
            poll.close()
        try:
            self.ser.close()
        except (serial.SerialException, OSError):
            pass
