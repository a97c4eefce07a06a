"""memonav_jax.xla_log: XLA's slow-compile alarm blocks on fd 2 become one warning line; the rest passes."""

from __future__ import annotations

import itertools
import os
import select
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from memonav_jax.xla_log import AlarmFilter, hold_start

ROOT = Path(__file__).resolve().parents[2]
STARS = b"*" * 32
STILL_COMPILING = (b"E1215 08:29:18.774846    1630 slow_operation_alarm.cc:73] \n" + STARS + b"\n"
                   b"[Compiling module jit_update] Very slow compile? If you want to file a bug, run with envvar "
                   b"XLA_FLAGS=--xla_dump_to=/tmp/foo and attach the results.\n" + STARS + b"\n")
TOOK = (b"2025-03-19 07:30:02.045318: E external/xla/xla/service/slow_operation_alarm.cc:140] "
        b"The operation took 2m12.85s\n\n" + STARS + b"\n"
        b"[Compiling module jit_train_step] Very slow compile? If you want to file a bug, run with envvar "
        b"XLA_FLAGS=--xla_dump_to=/tmp/foo and attach the results.\n" + STARS + b"\n")
STILL_WARNING = b"W memonav_jax: XLA is still compiling jit_update (slow compile)\n"
TOOK_WARNING = b"W memonav_jax: XLA compile of jit_train_step took 2m12.85s\n"


def pieces(block: bytes, cuts: list[int]) -> list[bytes]:
    """``block`` cut at the byte offsets ``cuts``."""
    edges = [0, *cuts, len(block)]
    return [block[a:b] for a, b in itertools.pairwise(edges)]


# Written by the child one os.write each, with a pause between, so that the filter reads them apart:
# cuts inside the log prefix, inside the file name, after the header line, inside the message.
WRITES = [b"first normal line\n",
          *pieces(TOOK, [9, 60, 120, 135, 200]),
          b"\r 10%|#     ", b"\r 20%|##    ",
          *pieces(STILL_COMPILING, [3, 30, 58, 100]),
          b"E0101 00:00:00.000001    7 other.cc:12] an unrelated error line stays\n",
          b"tail without a newline"]
EXPECTED = (b"first normal line\n" + TOOK_WARNING + b"\r 10%|#     \r 20%|##    \n" + STILL_WARNING
            + b"E0101 00:00:00.000001    7 other.cc:12] an unrelated error line stays\n"
            + b"python stderr line\n" + b"tail without a newline")

CHILD = textwrap.dedent("""
    import os, sys, time
    from memonav_jax.xla_log import quiet_compile_alarms
    first, second = quiet_compile_alarms(), quiet_compile_alarms()
    print(first, second, "jax" in sys.modules, os.isatty(2), flush=True)
    writes = {writes!r}
    for chunk in writes[:-1]:
        os.write(2, chunk)
        time.sleep(0.02)
    print("python stderr line", file=sys.stderr)
    os.write(2, writes[-1])
""")


def child_env(**extra: str) -> dict[str, str]:
    """The test's environment for a child Python: the repository importable, MEMONAV_XLA_ALARMS only from ``extra``."""
    env = {key: value for key, value in os.environ.items() if key != "MEMONAV_XLA_ALARMS"}
    return {**env, "PYTHONPATH": str(ROOT), **extra}


def run_child(**env_extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", CHILD.format(writes=WRITES)], cwd=ROOT, env=child_env(**env_extra),
                          capture_output=True, timeout=60, check=False)


def test_alarm_blocks_become_one_warning_each_and_the_rest_passes_in_order():
    done = run_child()
    assert done.returncode == 0, done.stderr.decode(errors="replace")
    assert done.stdout.split() == [b"True", b"True", b"False", b"False"]  # installed once; no JAX; a pipe
    assert b"Very slow compile" not in done.stderr and b"slow_operation_alarm" not in done.stderr
    assert done.stderr == EXPECTED


def test_asking_for_the_raw_log_leaves_fd2_alone():
    done = run_child(MEMONAV_XLA_ALARMS="1")
    assert done.returncode == 0, done.stderr.decode(errors="replace")
    assert done.stdout.split()[:2] == [b"False", b"False"]
    raw = b"".join(WRITES[:-1]) + b"python stderr line\n" + WRITES[-1]
    assert done.stderr == raw and done.stderr.count(b"Very slow compile?") == 2


def test_progress_text_passes_while_the_process_still_runs():
    script = textwrap.dedent("""
        import os, sys
        from memonav_jax.xla_log import quiet_compile_alarms
        quiet_compile_alarms()
        os.write(2, b"\\r 50%|#####     | 5/10")
        sys.stdin.readline()
    """)
    child = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, env=child_env(), stdin=subprocess.PIPE,
                             stderr=subprocess.PIPE)
    try:
        seen, deadline = b"", time.monotonic() + 20
        while b"5/10" not in seen and time.monotonic() < deadline:
            if select.select([child.stderr], [], [], 0.2)[0]:
                seen += os.read(child.stderr.fileno(), 4096)
        assert seen == b"\r 50%|#####     | 5/10"  # before the child goes on or exits
        child.stdin.write(b"\n")
        child.stdin.close()
        assert child.wait(timeout=20) == 0
    finally:
        child.kill()
        child.wait()
        child.stderr.close()


def test_a_terminal_stays_a_terminal():
    pty = pytest.importorskip("pty")
    master, slave = pty.openpty()
    try:
        import termios

        attributes = termios.tcgetattr(slave)
        attributes[1] &= ~termios.OPOST
        termios.tcsetattr(slave, termios.TCSANOW, attributes)
        child = subprocess.Popen([sys.executable, "-c", CHILD.format(writes=WRITES)], cwd=ROOT, env=child_env(),
                                 stdout=subprocess.PIPE, stderr=slave)
        os.close(slave)
        seen = b""
        while True:
            try:
                chunk = os.read(master, 4096)
            except OSError:  # EIO: the child and its filter have closed the terminal
                break
            if not chunk:
                break
            seen += chunk
        out, _ = child.communicate(timeout=60)
    finally:
        os.close(master)
    assert out.split() == [b"True", b"True", b"False", b"True"]  # the child's fd 2 is still a terminal
    assert seen == EXPECTED


def test_every_command_line_entry_point_filters_the_alarms():
    script = textwrap.dedent("""
        import os
        from memonav_jax.cli import entry_point

        @entry_point
        def main(argv=None):
            os.write(2, {alarm!r})
            return 0

        raise SystemExit(main([]))
    """).format(alarm=TOOK)
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=child_env(), capture_output=True, timeout=60,
                          check=False)
    assert done.returncode == 0 and done.stderr == TOOK_WARNING


def test_what_a_crashing_process_wrote_last_still_comes_out():
    script = textwrap.dedent("""
        import os
        from memonav_jax.xla_log import quiet_compile_alarms
        quiet_compile_alarms()
        os.write(2, b"F0101 00:00:00.000001    7 x.cc:1] Check failed: the last words\\n")
        os.abort()
    """)
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=child_env(), capture_output=True, timeout=60,
                          check=False)
    assert done.returncode != 0 and done.stderr.endswith(b"Check failed: the last words\n")


def test_unusable_stderr_is_left_alone():
    script = "import os; os.close(2)\nfrom memonav_jax.xla_log import quiet_compile_alarms\nprint(quiet_compile_alarms())"
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=child_env(), capture_output=True, timeout=60,
                          check=False)
    assert done.stdout.strip() == b"False"


def test_the_filter_byte_by_byte_matches_the_filter_in_one_piece():
    stream = b"".join(WRITES)
    whole, single = AlarmFilter(), AlarmFilter()
    at_once = whole.feed(stream, now=0.0) + whole.flush()
    one_by_one = b"".join(single.feed(stream[i:i + 1], now=0.0) for i in range(len(stream))) + single.flush()
    assert at_once == one_by_one
    assert at_once == EXPECTED.replace(b"python stderr line\n", b"")


def test_only_a_possible_alarm_line_start_is_held_and_only_for_a_while():
    assert hold_start(b"\r 50%|#####| 12/20") == len(b"\r 50%|#####| 12/20")
    assert hold_start(b"step 12") == len(b"step 12")
    assert hold_start(b"\r 50%\rE1215 08:2") == len(b"\r 50%\r")
    assert hold_start(b"E1215 08:29:18.774846    1630 other.cc:7] x") == len(b"E1215 08:29:18.774846    1630 other.cc:7] x")
    alarm = AlarmFilter()
    assert alarm.feed(b"\r 50%\rE1215 08:2", now=0.0) == b"\r 50%\r" and alarm.holding
    assert alarm.release_stale(now=0.5) == b""
    assert alarm.release_stale(now=1.5) == b"E1215 08:2" and not alarm.holding


def test_a_block_that_is_no_alarm_passes_unchanged():
    header = b"E1215 08:29:18.774846    1630 slow_operation_alarm.cc:73] \n"
    alarm = AlarmFilter()
    assert alarm.feed(header, now=0.0) == b"" and alarm.holding
    assert alarm.feed(b"something else\nnext\n", now=0.0) == header + b"something else\nnext\n"
    assert not alarm.holding
