"""XLA's "Very slow compile?" alarm, written as one warning line instead of an error block.

XLA's C++ code (``xla/service/slow_operation_alarm.cc``) logs a long compile at error level
straight to file descriptor 2, as a block of the form::

    E1215 08:29:18.774846    1630 slow_operation_alarm.cc:140] The operation took 2m12.85s

    ********************************
    [Compiling module jit_update] Very slow compile? If you want to file a bug, run with ...
    ********************************

(or with a ``2025-03-19 07:30:02.045318: E external/xla/.../slow_operation_alarm.cc:73]`` prefix).
A slow compile is no error for us.  `quiet_compile_alarms` puts a filter on fd 2 that replaces
each such block by one line, ``W memonav_jax: XLA compile of jit_update took 2m12.85s`` (or
``W memonav_jax: XLA is still compiling jit_update (slow compile)`` for the alarm XLA writes while the
compile runs), and passes everything else through unchanged: text that cannot begin an alarm
line (a progress bar's ``\\r`` updates included) goes out as soon as it arrives.

``MEMONAV_XLA_ALARMS=1`` (or ``enabled=False``) leaves fd 2 untouched: XLA's raw log.

The filter runs as a small process of its own (this file run as a script), so that what a crashing
process wrote last still comes out.  This module imports only the standard library (no JAX).
"""

from __future__ import annotations

import atexit
import os
import re
import select
import subprocess
import sys
import threading
import time

try:  # POSIX terminals: the filter keeps a terminal a terminal (a pty in front of it)
    import fcntl
    import termios
except ImportError:  # pragma: no cover - not POSIX
    fcntl = termios = None

ENV_VAR = "MEMONAV_XLA_ALARMS"
WARNING_PREFIX = b"W memonav_jax: "
HOLD_TIMEOUT_S = 1.0  # a partial line that could begin an alarm is let out after this long without its end
BLOCK_TIMEOUT_S = 2.0  # an alarm block still open after this long is let out as it is
MAX_BLOCK_BYTES = 1 << 16
MAX_BLOCK_LINES = 200
MAX_HEADER_BYTES = 4096
SUMMARY_CHARS = 160

# The two log-line prefixes XLA writes: absl (``E1215 08:29:18.774846    1630 ``) and
# tsl (``2025-03-19 07:30:02.045318: E ``).
ABSL_TOKENS = (rb"[EWIF]", *[rb"\d"] * 4, b" ", rb"\d", rb"\d", b":", rb"\d", rb"\d", b":", rb"\d", rb"\d",
               rb"\.", rb"\d+", b" +", rb"\d+", b" ")
TSL_TOKENS = (*[rb"\d"] * 4, b"-", rb"\d", rb"\d", b"-", rb"\d", rb"\d", b" ", rb"\d", rb"\d", b":", rb"\d",
              rb"\d", b":", rb"\d", rb"\d", rb"\.", rb"\d+", b":", b" ", rb"[EWIF]", b" ")


def prefix_pattern(tokens: tuple[bytes, ...]) -> bytes:
    """A regex matching every prefix of ``b"".join(tokens)`` (each token one character class, maybe repeated)."""
    pattern = b""
    for token in reversed(tokens):
        pattern = b"(?:" + token + pattern + b")?"
    return pattern


LOG_PREFIX = b"(?:" + b"".join(ABSL_TOKENS) + b"|" + b"".join(TSL_TOKENS) + b")"
LOG_PREFIX_RE = re.compile(LOG_PREFIX)
LOG_PREFIX_PARTIAL_RE = re.compile(b"(?:" + prefix_pattern(ABSL_TOKENS) + b"|" + prefix_pattern(TSL_TOKENS) + b")")
ALARM_FILE = rb"(?:[\w.\-]*/)*slow_operation_alarm\.cc"
# After a complete log prefix: the source path so far, which may still end in slow_operation_alarm.cc.
PATH_PARTIAL_RE = re.compile(rb"[\w./\-]*|" + ALARM_FILE + rb"(?::\d*(?:\][^\r\n]*)?)?")
HEADER_RE = re.compile(LOG_PREFIX + ALARM_FILE + rb":\d+\]")
TOOK_RE = re.compile(rb"The operation took\s+(\S+?)\.?\s*$")
MODULE_RE = re.compile(rb"\[Compiling module (.+?)\]")
STARS_RE = re.compile(rb"\*{8,}")
CANDIDATE_BYTES = frozenset(b"EWIF0123456789")


def could_begin_alarm(text: bytes) -> bool:
    """Whether ``text`` (no newline) could still grow into the first line of a slow_operation_alarm block."""
    if not text or len(text) > MAX_HEADER_BYTES or b"\r" in text or b"\n" in text:
        return False
    prefix = LOG_PREFIX_RE.match(text)
    if prefix is None:
        return LOG_PREFIX_PARTIAL_RE.fullmatch(text) is not None
    return PATH_PARTIAL_RE.fullmatch(text, prefix.end()) is not None


def hold_start(partial: bytes) -> int:
    """Where the part of ``partial`` (text after the last newline) that must wait for more bytes begins.

    That part is a possible beginning of an alarm line: from the start of ``partial``, from just
    after its last ``\\r``, or (six bytes or more, so that a bare number is never held) from inside
    it.  Returns ``len(partial)`` when nothing needs to wait.
    """
    line_start = partial.rfind(b"\r") + 1
    for index in range(max(line_start, len(partial) - MAX_HEADER_BYTES), len(partial)):
        if partial[index] not in CANDIDATE_BYTES:
            continue
        if (index == line_start or len(partial) - index >= 6) and could_begin_alarm(partial[index:]):
            return index
    return len(partial)


def summary_line(header: bytes, message: list[bytes]) -> bytes:
    """The one warning line that replaces an alarm block (``header``: its log line; ``message``: its text lines)."""
    took = TOOK_RE.search(header[HEADER_RE.search(header).end():].strip())
    text = b" ".join(line.strip() for line in message)
    module = MODULE_RE.search(text)
    if module is not None:
        name = module.group(1)
        body = (b"XLA compile of " + name + b" took " + took.group(1) if took
                else b"XLA is still compiling " + name + b" (slow compile)")
    else:
        first = message[0].strip()[:SUMMARY_CHARS] if message else b"(no message)"
        body = (b"XLA slow operation took " + took.group(1) + b": " + first if took
                else b"XLA slow operation still running: " + first)
    return WARNING_PREFIX + body + b"\n"


class WrittenBytes(list):
    """The chunks one `AlarmFilter.feed` writes out; keeps the filter's ``mid_line`` up to date."""

    def __init__(self, owner: AlarmFilter) -> None:
        super().__init__()
        self.owner = owner

    def append(self, chunk: bytes) -> None:
        if chunk:
            super().append(chunk)
            self.owner.mid_line = not chunk.endswith(b"\n")

    def joined(self) -> bytes:
        return b"".join(self)


class AlarmFilter:
    """The byte-stream rewrite: `feed` bytes in, get the bytes to write out (no file descriptors here).

    In a block (after an alarm's log line) the filter expects blank lines, a line of asterisks,
    the message and a closing line of asterisks; anything else, or a block that grows past
    ``MAX_BLOCK_LINES`` / ``MAX_BLOCK_BYTES``, is let out unchanged.
    """

    def __init__(self) -> None:
        self.pending = b""  # bytes not written yet: a partial line that could begin an alarm, or unread input
        self.block: list[bytes] | None = None  # the held lines of an open alarm block (header first)
        self.block_opened = False  # whether the block's opening asterisk line has been seen
        self.message: list[bytes] = []
        self.held_since: float | None = None
        self.mid_line = False  # whether the bytes written so far end inside a line (a progress bar's text)

    @property
    def holding(self) -> bool:
        """Whether some bytes are held back (waiting for the rest of a possible alarm)."""
        return bool(self.pending) or self.block is not None

    def feed(self, data: bytes, now: float | None = None) -> bytes:
        """The bytes that can be written out once ``data`` has arrived (alarm blocks replaced)."""
        self.pending += data
        out = self._run()
        if self.holding and self.held_since is None:
            self.held_since = time.monotonic() if now is None else now
        elif not self.holding:
            self.held_since = None
        return out

    def release_stale(self, now: float | None = None) -> bytes:
        """The held bytes, unchanged, when they have waited past their timeout (else ``b""``)."""
        if self.held_since is None:
            return b""
        waited = (time.monotonic() if now is None else now) - self.held_since
        if waited < (BLOCK_TIMEOUT_S if self.block is not None else HOLD_TIMEOUT_S):
            return b""
        return self.flush()

    def flush(self) -> bytes:
        """Everything still held, unchanged (an unfinished block is written as it came)."""
        out = b"".join(self.block or []) + self.pending
        if out:
            self.mid_line = not out.endswith(b"\n")
        self.pending, self.block, self.message, self.block_opened, self.held_since = b"", None, [], False, None
        return out

    def _run(self) -> bytes:
        out = WrittenBytes(self)
        while True:
            newline = self.pending.find(b"\n")
            if self.block is None:
                if newline < 0:
                    cut = hold_start(self.pending)
                    out.append(self.pending[:cut])
                    self.pending = self.pending[cut:]
                    if cut:  # what is held now began after what went out: its wait starts now
                        self.held_since = None
                    return out.joined()
                line, self.pending = self.pending[:newline + 1], self.pending[newline + 1:]
                header = HEADER_RE.search(line)
                if header is None:
                    out.append(line)
                    continue
                out.append(line[:header.start()])
                self.block, self.block_opened, self.message = [line[header.start():]], False, []
                self.held_since = None
                continue
            if newline < 0:
                if len(self.pending) + sum(map(len, self.block)) > MAX_BLOCK_BYTES:
                    out.append(self.flush())
                return out.joined()
            line, self.pending = self.pending[:newline + 1], self.pending[newline + 1:]
            out.append(self._block_line(line))

    def _block_line(self, line: bytes) -> bytes:
        """Takes one line of an open block; returns what to write (the summary, or the block let out)."""
        stripped = line.strip()
        is_stars = STARS_RE.fullmatch(stripped) is not None
        if not self.block_opened:
            if not stripped or is_stars:
                self.block.append(line)
                self.block_opened = is_stars
                return b""
            return self._let_out(line)
        if is_stars and self.message:
            out = (b"\n" if self.mid_line else b"") + summary_line(self.block[0], self.message)
            self.block, self.message, self.block_opened, self.held_since = None, [], False, None
            return out
        self.block.append(line)
        if stripped:
            self.message.append(line)
        if len(self.block) > MAX_BLOCK_LINES or sum(map(len, self.block)) > MAX_BLOCK_BYTES:
            return self._let_out(b"")
        return b""

    def _let_out(self, line: bytes) -> bytes:
        """Ends an open block that is no alarm: its lines go out unchanged, ``line`` is read again."""
        out = b"".join(self.block)
        self.block, self.message, self.block_opened, self.held_since = None, [], False, None
        self.pending = line + self.pending
        return out


def write_all(fd: int, data: bytes) -> None:
    """Writes ``data`` to ``fd`` (waits on a non-blocking descriptor; drops what cannot be written)."""
    view = memoryview(data)
    stalls = 0
    while view:
        try:
            view = view[os.write(fd, view):]
        except BlockingIOError:
            stalls += 1
            if stalls > 50:
                return
            select.select([], [fd], [], 0.1)
        except OSError:
            return


class StderrPump:
    """The loop of the filter process: reads what was written to fd 2, writes it filtered to the original stderr.

    It runs in a process of its own (``python xla_log.py``, stdin: the read end of the pipe or
    pty, stdout: the original stderr), so that what the main process wrote just before it crashed
    (an XLA check failure, then abort) still comes out; it ends when every writer has closed.
    """

    def __init__(self, read_fd: int, original_fd: int, mirror_tty: bool) -> None:
        self.read_fd, self.original_fd, self.mirror_tty = read_fd, original_fd, mirror_tty
        self.filter: AlarmFilter | None = AlarmFilter()
        self.window_size: bytes | None = None

    def write(self, data: bytes) -> None:
        if data:
            write_all(self.original_fd, data)

    def process(self, data: bytes) -> bytes:
        """``data`` filtered; on any failure of the filter, the filter is dropped and bytes pass raw."""
        if self.filter is None:
            return data
        held_before = b"".join(self.filter.block or []) + self.filter.pending
        try:
            return self.filter.feed(data)
        except Exception:  # noqa: BLE001 - never lose output or stall the writers over a filter bug
            self.filter = None
            return held_before + data

    def release_stale(self) -> bytes:
        """What has been held too long, unchanged."""
        if self.filter is None:
            return b""
        try:
            return self.filter.release_stale()
        except Exception:  # noqa: BLE001 - as in process: raw from here on
            held = b"".join(self.filter.block or []) + self.filter.pending
            self.filter = None
            return held

    def copy_window_size(self) -> None:
        """Keeps the pty's window size equal to the terminal's (progress bars read it)."""
        if not self.mirror_tty:
            return
        try:
            size = fcntl.ioctl(self.original_fd, termios.TIOCGWINSZ, b"\0" * 8)
            if size != self.window_size:
                fcntl.ioctl(self.read_fd, termios.TIOCSWINSZ, size)  # the pty's master sets its size
                self.window_size = size
        except OSError:
            self.mirror_tty = False

    def run(self) -> None:
        """Copies until every writer has closed fd 2's pipe (or pty), then writes out what is still held."""
        while True:
            self.copy_window_size()
            holding = self.filter is not None and self.filter.holding
            try:
                ready, _, _ = select.select([self.read_fd], [], [], 0.05 if holding else 0.5)
                data = os.read(self.read_fd, 65536) if ready else None
            except InterruptedError:
                continue
            except OSError:  # EIO: the pty's last writer has closed
                data = b""
            if data == b"":
                self.write(self.filter.flush() if self.filter is not None else b"")
                return
            self.write(self.process(data) if data is not None else self.release_stale())


def pump_main() -> None:
    """The filter process: stdin is what the main process writes to fd 2, stdout the original stderr."""
    import signal

    for name in ("SIGINT", "SIGTERM", "SIGHUP", "SIGPIPE"):  # it ends when its writers do, not before
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), signal.SIG_IGN)
    StderrPump(0, 1, mirror_tty=len(sys.argv) > 1 and sys.argv[1] == "pty").run()


_LOCK = threading.Lock()
_PUMP: subprocess.Popen | None = None
_PUMP_PID_OWNER: int | None = None
_ORIGINAL_FD: int | None = None


def raw_log_asked() -> bool:
    """Whether ``MEMONAV_XLA_ALARMS`` asks for XLA's raw log (set to anything but ``''``, ``0``, ``false``, ``no``)."""
    return os.environ.get(ENV_VAR, "").strip().lower() not in ("", "0", "false", "no", "off")


def stderr_writes_to_fd2() -> bool:
    """Whether ``sys.stderr`` writes to file descriptor 2 (not when a test harness or caller redirected it)."""
    try:
        return sys.stderr is not None and sys.stderr.fileno() == 2
    except (AttributeError, ValueError, OSError):
        return False


def open_filter_channel(original_fd: int) -> tuple[int, int, bool]:
    """``(read_fd, write_fd, is_pty)``: a pty when fd 2 is a terminal (so that isatty and the window size stay), else a pipe."""
    if termios is not None and os.isatty(original_fd):
        try:
            master, slave = os.openpty()
        except OSError:
            master = slave = None
        if master is not None:
            try:
                attributes = termios.tcgetattr(slave)
                attributes[1] &= ~termios.OPOST  # bytes pass as written (no \n -> \r\n)
                termios.tcsetattr(slave, termios.TCSANOW, attributes)
                return master, slave, True
            except (OSError, termios.error):
                os.close(master)
                os.close(slave)
    read_fd, write_fd = os.pipe()
    if fcntl is not None and hasattr(fcntl, "F_SETPIPE_SZ"):
        try:  # room for a burst of logging
            fcntl.fcntl(write_fd, fcntl.F_SETPIPE_SZ, 1 << 20)
        except OSError:
            pass
    return read_fd, write_fd, False


def quiet_compile_alarms(enabled: bool | None = None) -> bool:
    """Filters XLA's slow-compile alarm blocks out of fd 2, each replaced by one warning line.

    Installed once per process (later calls return ``True`` at once); ``enabled=None`` reads
    ``MEMONAV_XLA_ALARMS`` (``1``: keep the raw log), ``enabled=False`` changes nothing.  fd 2 is
    left alone when it is not open, when ``sys.stderr`` does not write to it (a caller or test
    harness redirected Python's stderr) or off POSIX.  fd 2 becomes the write end of a pipe (a
    pty when it was a terminal) read by a small filter process that writes to the original
    stderr and outlives a crash of this one; at interpreter exit fd 2 gets its file back and the
    filter writes out what it still holds.  ``sys.stderr`` keeps working: its writes pass through
    the filter.  Returns whether the filter is on.
    """
    global _PUMP, _PUMP_PID_OWNER, _ORIGINAL_FD
    with _LOCK:
        if _PUMP is not None:
            return True
        if enabled is None:
            enabled = not raw_log_asked()
        if not enabled or os.name != "posix" or not stderr_writes_to_fd2():
            return False
        try:
            os.fstat(2)
            original_fd = os.dup(2)
        except OSError:
            return False
        try:
            read_fd, write_fd, is_pty = open_filter_channel(original_fd)
        except OSError:
            os.close(original_fd)
            return False
        try:
            pump = subprocess.Popen([sys.executable, "-I", "-S", os.path.abspath(__file__), "pty" if is_pty else "pipe"],
                                    stdin=read_fd, stdout=original_fd, stderr=subprocess.DEVNULL, close_fds=True,
                                    start_new_session=True)
        except (OSError, ValueError, subprocess.SubprocessError):
            for fd in (read_fd, write_fd, original_fd):
                os.close(fd)
            return False
        os.close(read_fd)
        try:
            sys.stderr.flush()
        except (OSError, ValueError):
            pass
        try:
            os.dup2(write_fd, 2)
        except OSError:
            os.close(write_fd)
            os.close(original_fd)
            pump.wait()
            return False
        os.close(write_fd)
        _PUMP, _PUMP_PID_OWNER, _ORIGINAL_FD = pump, os.getpid(), original_fd
        atexit.register(restore_stderr)
        return True


def restore_stderr() -> None:
    """Gives fd 2 back its original file and lets the filter write out what it still holds (run at exit)."""
    global _PUMP
    with _LOCK:
        pump, _PUMP = _PUMP, None
    if pump is None or _PUMP_PID_OWNER != os.getpid():  # a forked child leaves its parent's filter alone
        return
    try:
        sys.stderr.flush()
    except (OSError, ValueError, AttributeError):
        pass
    try:
        os.dup2(_ORIGINAL_FD, 2)  # closes our write end: the filter sees the end of its input
    except OSError:
        pass
    try:
        pump.wait(timeout=2.0)  # a child process still writing to the old fd 2 keeps it running, output intact
    except subprocess.TimeoutExpired:
        pass


if __name__ == "__main__":
    pump_main()
