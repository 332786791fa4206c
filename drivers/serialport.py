"""Opening serial ports for the servo SDKs: exclusive, with errors a user can act on.

Both SDKs create their ``serial.Serial`` themselves in ``PortHandler.setupPort``;
:func:`exclusive_port_handler` subclasses a vendor's PortHandler so that

- the port is opened with ``exclusive=True`` (an advisory ``flock``: a second
  armctl, or any program that also locks, gets "busy" instead of a garbled bus);
- "permission denied", "no such port" and "busy" become a :class:`PortError`
  that says what to do;
- ``clearPort()`` discards stale input before every request (the Feetech SDK's
  version only drains output, so a late reply would be read as the next answer);
- the SDKs' packet timers run on the monotonic clock, not wall-clock time;
- ``readPort`` waits for input in ``select()`` (until the SDK's packet timer
  runs out, a few milliseconds at most per call) instead of returning at once:
  the SDKs poll for replies in a tight loop, which burnt a core while waiting;
  it then reads what is there with one ``os.read`` (pyserial's read adds a
  second select and its own timer on every call).

:func:`latency_timer_ms` / :func:`latency_warning` read the FTDI adapter's USB
latency timer from sysfs (16 ms by default; 1 ms is what a fast loop needs).
Where sysfs has none (another adapter, a pseudo-terminal), the drivers time a
few requests at open and :func:`measured_latency_ms` / :func:`latency_warning`
tell the same from the round trips.

While a port is open, a small file names the process that holds it
(:func:`port_holder`), keyed by the port's real path, so ``armctl stop`` in
another terminal can find the move to stop. It lives in
``$XDG_RUNTIME_DIR/armctl`` (else ``/tmp/armctl-<uid>``); a file whose process
no longer holds the port is stale and ignored.
"""

from __future__ import annotations

import errno
import os
import select
import statistics
import tempfile
import time
from pathlib import Path
from collections.abc import Sequence
from typing import Any, TypeVar

import serial

from armctl.models.errors import PortError

USB_SERIAL_SYSFS = Path("/sys/bus/usb-serial/devices")

H = TypeVar("H")

# An FTDI chip holds a short reply until its latency timer runs out, and the timer restarts with every
# packet it sends (FTDI AN232B-04, "Small Amounts of Data and End of Buffer Conditions"): a request sent
# as soon as the previous reply is in waits the whole timer. Half the factory 16 ms is never reached by
# a timer set to 1 ms (nor by a pty or the OS alone), always by one at 16 ms.
LATENCY_PROBES = 5  # requests timed at open where sysfs has no latency timer
MEASURED_LATENCY_WARN_MS = 8.0  # a measured adapter latency from this on [ms] is warned about and allowed for

READ_WAIT_MAX_S = 0.002  # longest one readPort call waits for input [s]; the SDK's timer decides the rest


def open_serial(port: str, baud: int) -> serial.Serial:
    """Open ``port`` the way the SDKs do (8N1, non-blocking reads), but exclusively.

    Raises PortError naming the port and the remedy.
    """
    try:
        return serial.Serial(port=port, baudrate=baud, bytesize=serial.EIGHTBITS, timeout=0, exclusive=True)
    except serial.SerialException as e:
        raise port_error(port, e) from e
    except OSError as e:
        raise port_error(port, e) from e


def port_error(port: str, e: BaseException) -> PortError:
    """A PortError for a failure to open ``port``, classified by errno."""
    code = getattr(e, "errno", None)
    text = str(e)
    if code in (errno.EACCES, errno.EPERM):
        return PortError(
            f"permission denied on {port}: add your user to the dialout group "
            "(sudo usermod -aG dialout $USER), then log out and in again"
        )
    if code == errno.ENOENT or (code is None and not os.path.exists(port)):
        return PortError(
            f"serial port {port} does not exist: check the USB cable and the port name "
            "(ls /dev/ttyUSB* /dev/ttyACM* /dev/serial/by-id/)"
        )
    if code in (errno.EBUSY, errno.EAGAIN, errno.EWOULDBLOCK) or "exclusively lock" in text:
        return PortError(
            f"serial port {port} is busy: another program holds it (close it, or find it with: fuser {port})"
        )
    return PortError(f"cannot open serial port {port}: {text}")


def exclusive_port_handler(base: type[H], port: str) -> H:
    """An instance of a subclass of the SDK's ``base`` PortHandler with the fixes above."""

    class ExclusivePortHandler(base):  # type: ignore[misc, valid-type]
        def setupPort(self, cflag_baud: int) -> bool:  # noqa: N802 (SDK name)
            if self.is_open:
                self.closePort()
            self.ser = open_serial(self.port_name, self.baudrate)
            claim_port(self.port_name)
            self.is_open = True
            self.ser.reset_input_buffer()
            self.tx_time_per_byte = (1000.0 / self.baudrate) * 10.0
            return True

        def clearPort(self) -> None:  # noqa: N802
            self.ser.reset_input_buffer()

        def getCurrentTime(self) -> float:  # noqa: N802  [ms]
            return time.monotonic() * 1000.0

        def readPort(self, length: int) -> bytes:  # noqa: N802
            # Sleep until input arrives, but never past the SDK's packet timer (its timeout stays its own)
            # and never long (callers with their own listening windows still get control back quickly).
            fd = getattr(self.ser, "fd", None)  # pyserial's POSIX port (opened non-blocking); else its own read
            if fd is None:
                return self.ser.read(length)
            remaining = min(1e-3 * (self.packet_timeout - self.getTimeSinceStart()), READ_WAIT_MAX_S)
            if not select.select([fd], [], [], max(remaining, 0.0))[0]:
                return b""
            try:
                data = os.read(fd, length)  # what is there, up to length: the SDK asks again for the rest
            except (BlockingIOError, InterruptedError):
                return b""
            if not data:  # readable but empty: the other end is gone (pyserial raises the same)
                raise serial.SerialException("device reports readiness to read but returned no data "
                                             "(device disconnected or multiple access on port?)")
            return data

        def closePort(self) -> None:  # noqa: N802
            try:
                if self.ser is not None:
                    self.ser.close()
            except (OSError, serial.SerialException):
                pass
            if self.is_open:
                release_port(self.port_name)
            self.is_open = False

    return ExclusivePortHandler(port)


def open_port_handler(base: type[H], port: str, baud: int) -> H:
    """Create and open an exclusive PortHandler at ``baud``; PortError on any failure."""
    handler: Any = exclusive_port_handler(base, port)
    if handler.getCFlagBaud(baud) <= 0:
        raise PortError(f"baud rate {baud} is not supported by the SDK; use one of the servo's standard rates")
    handler.baudrate = baud
    if not handler.openPort():
        raise PortError(f"cannot open serial port {port} at {baud} baud")
    return handler


def _tty_name(port: str) -> str:
    return Path(os.path.realpath(port)).name


def latency_timer_ms(port: str, sysfs: Path = USB_SERIAL_SYSFS) -> int | None:
    """The USB latency timer of ``port``'s FTDI adapter [ms], or None where there is none."""
    path = Path(sysfs) / _tty_name(port) / "latency_timer"
    try:
        return int(path.read_text().strip())
    except (OSError, ValueError):
        return None


def measured_latency_ms(round_trips: Sequence[float], wire: float) -> float | None:
    """The adapter latency [ms] that back-to-back requests show: the median round trip [s] less the
    bytes' time on the wire both ways ``wire`` [s]; None without round trips."""
    if not round_trips:
        return None
    return max(0.0, 1e3 * (statistics.median(round_trips) - wire))


def latency_warning(port: str, sysfs: Path = USB_SERIAL_SYSFS, *, measured_ms: float | None = None) -> str | None:
    """A warning to show when the adapter's latency timer is not 1 ms, else None.

    From sysfs where the adapter has its latency timer there; else from
    ``measured_ms`` (:func:`measured_latency_ms`), when that is at least
    MEASURED_LATENCY_WARN_MS.
    """
    ms = latency_timer_ms(port, sysfs)
    fix = f"set it to 1 ms: echo 1 | sudo tee {Path(sysfs) / _tty_name(port) / 'latency_timer'}"
    if ms is None:
        if measured_ms is None or measured_ms < MEASURED_LATENCY_WARN_MS:
            return None
        return (f"the USB latency timer of {port} seems to be about {measured_ms:.0f} ms (measured: a reply takes "
                f"that long to come), which slows every servo reply; {fix}")
    if ms == 1:
        return None
    return f"the USB latency timer of {port} is {ms} ms, which slows every servo reply; {fix}"


# ---------------------------------------------------------------- who holds a port
def holder_dir() -> Path:
    """Where the holder files live: ``$XDG_RUNTIME_DIR/armctl``, else ``<tmp>/armctl-<uid>``."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime:
        return Path(runtime) / "armctl"
    return Path(tempfile.gettempdir()) / f"armctl-{os.getuid()}"


def _holder_file(port: str) -> Path:
    real = os.path.realpath(port)
    return holder_dir() / (real.strip("/").replace("/", "_") + ".pid")


def claim_port(port: str) -> None:
    """Record this process as the holder of ``port`` (best effort: a failure only disables ``armctl stop``)."""
    path = _holder_file(port)
    try:
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}")
        tmp.write_text(f"{os.getpid()}\n{os.path.realpath(port)}\n")
        os.replace(tmp, path)
    except OSError:
        pass


def release_port(port: str) -> None:
    """Remove the holder file of ``port`` if it names this process."""
    path = _holder_file(port)
    try:
        if _read_holder(path)[0] == os.getpid():
            path.unlink()
    except OSError:
        pass


def _read_holder(path: Path) -> tuple[int | None, str]:
    try:
        pid, real = (path.read_text().splitlines() + ["", ""])[:2]
        return int(pid), real
    except (OSError, ValueError):
        return None, ""


def _holds(pid: int, real: str) -> bool:
    """Whether process ``pid`` is alive and (where /proc tells) has ``real`` open."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # alive, someone else's
    fds = Path(f"/proc/{pid}/fd")
    try:
        return any(os.readlink(fd) == real for fd in fds.iterdir())
    except FileNotFoundError:
        return not Path("/proc/self").exists()  # gone; or no /proc at all (not Linux): alive is all one knows
    except OSError:
        return True  # alive, but its descriptors cannot be read: trust the file


def port_holder(port: str) -> int | None:
    """The pid of the armctl process that holds ``port`` open, or None."""
    pid, real = _read_holder(_holder_file(port))
    return pid if pid is not None and _holds(pid, real) else None


def port_holders() -> dict[str, int]:
    """Every port an armctl process of this user holds now: real path -> pid."""
    out: dict[str, int] = {}
    try:
        files = sorted(holder_dir().glob("*.pid"))
    except OSError:
        return out
    for path in files:
        pid, real = _read_holder(path)
        if pid is not None and _holds(pid, real):
            out[real] = pid
    return out
