"""Stopping a training job on SIGINT (Ctrl-C) or SIGTERM: checkpoint at the next update boundary.

The first signal asks the job to stop: the stage loop finishes the update it is in, saves a
checkpoint and raises `Interrupted`.  A signal that comes before training has begun (scene
generation, pool building) or a second signal stops at once, without a new checkpoint.  Python
runs signal handlers only between bytecodes, so a signal that arrives while XLA compiles an
update takes effect when that compilation returns.
"""

from __future__ import annotations

import signal
import sys
import threading
from typing import Self

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(Exception):
    """A stop signal ended the job.

    signal_number: the signal (SIGINT 2, SIGTERM 15); `exit_code` is 128 + it (130, 143), the
    shell's convention.  checkpointed: whether the job saved a checkpoint for this stop (False
    when it stopped at once).  step: the global step of the run's latest checkpoint, or None.
    """

    def __init__(self, signal_number: int, checkpointed: bool, step: int | None = None):
        super().__init__(f"stopped by {signal.Signals(signal_number).name}")
        self.signal_number, self.checkpointed, self.step = signal_number, checkpointed, step

    @property
    def exit_code(self) -> int:
        return 128 + self.signal_number

    @property
    def signal_name(self) -> str:
        return signal.Signals(self.signal_number).name


class StopSignals:
    """Context manager that turns SIGINT / SIGTERM into a stop request (`received`).

    Until `armed` is set (nothing trained yet), and for a second signal, the handler raises
    `Interrupted` at once.  Handlers are installed only in the main thread (elsewhere Python
    refuses them) and the previous handlers come back on exit.
    """

    def __init__(self):
        self.received: int | None = None
        self.armed = False
        self._previous = {}

    def __enter__(self) -> Self:
        if threading.current_thread() is threading.main_thread():
            for number in STOP_SIGNALS:
                self._previous[number] = signal.signal(number, self._handle)
        return self

    def __exit__(self, *exc_info) -> None:
        for number, handler in self._previous.items():
            signal.signal(number, handler)
        self._previous = {}

    def _handle(self, signal_number: int, frame) -> None:
        if not self.armed or self.received is not None:
            raise Interrupted(signal_number, checkpointed=False)
        self.received = signal_number
        print(f"\n{signal.Signals(signal_number).name} received: stopping after this update with a checkpoint "
              "(send it again to stop at once, without one)", file=sys.stderr, flush=True)
