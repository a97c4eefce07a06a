"""What every command line shares: the one way a CLI refuses bad input and exits.

`error_exit(problem)` prints ``error: <message>`` (one line) to stderr and exits with status 2
(or the status given); `refusing(*errors)` turns those exception types, raised inside its block,
into that exit; `parse_with_overrides` reads dotted ``key=value`` config overrides from
anywhere on the command line (one spelling for every CLI); `entry_point` makes a ``main(argv) -> int`` return the status of such an exit
instead of raising it, so tests and callers get the code.  Every entry point
(`memonav_jax.train`, `memonav_jax.evaluate`, `memonav_jax.export`, tools/) exits through them,
so a bad input never ends in a traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import re
import sys
from collections.abc import Callable, Iterator
from typing import NoReturn

from memonav_jax.compilation import lighter_cpu_codegen
from memonav_jax.xla_log import quiet_compile_alarms

USAGE_STATUS = 2
XLA_FAILURE_STATUS = 4  # XLA could not compile or run a program (out of memory, a compiler error)
OVERRIDE_PATTERN = re.compile(r"^[A-Za-z_]\w*(?:\.\w+)*=")


class ErrorExit(SystemExit):
    """The exit `error_exit` raises (a SystemExit: uncaught, it ends the process with its code)."""


def error_message(problem: BaseException | str) -> str:
    """The one-line text of an exception or message (newlines folded into spaces)."""
    return " ".join(str(problem).split("\n"))


def error_exit(problem: BaseException | str, status: int = USAGE_STATUS) -> NoReturn:
    """Prints ``error: <message>`` to stderr and exits with ``status`` (2: bad input)."""
    print(f"error: {error_message(problem)}", file=sys.stderr, flush=True)
    raise ErrorExit(status)


@contextlib.contextmanager
def refusing(*errors: type[BaseException], status: int = USAGE_STATUS) -> Iterator[None]:
    """Within the block, an exception of one of ``errors`` becomes `error_exit(exc, status)`."""
    try:
        yield
    except errors as exc:
        error_exit(exc, status)


def entry_point(main: Callable[..., int]) -> Callable[..., int]:
    """Decorates ``main(argv=None) -> int``: an `error_exit` inside returns its status.

    Before ``main`` runs, XLA's slow-compile alarms are turned into one warning line each
    (`memonav_jax.xla_log.quiet_compile_alarms`; ``MEMONAV_XLA_ALARMS=1`` keeps XLA's raw log), and
    on a CPU-only host XLA's CPU code generation is made lighter (`compilation.lighter_cpu_codegen`).
    """

    @functools.wraps(main)
    def wrapped(*args, **kwargs) -> int:
        quiet_compile_alarms()
        lighter_cpu_codegen()
        try:
            return main(*args, **kwargs)
        except ErrorExit as exc:
            return int(exc.code)

    return wrapped


def xla_failure_message(failure: BaseException, backend: str, memory_advice: str, other_advice: str) -> str:
    """One line for a `jax.errors.JaxRuntimeError`: XLA's words (shortened) and the advice that fits
    them, `memory_advice` when the device ran out of memory, else `other_advice`."""
    text = " ".join(str(failure).split())
    detail = text if len(text) <= 400 else text[:400] + " ..."
    if "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower():
        return f"the {backend} ran out of memory ({detail}); {memory_advice}"
    return f"XLA could not compile or run the program on the {backend} ({detail}); {other_advice}"


def parse_with_overrides(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> argparse.Namespace:
    """``parser``'s namespace with ``overrides``: every ``key=value`` word of ``argv`` (dotted key).

    The overrides are taken out before parsing, so they may follow a flag that takes several
    values (``--episodes a.json b.json env.max_steps=300``).  The parser should declare a
    positional ``overrides`` (``nargs="*"``) for its help text.  A flag's value that looks like
    ``key=value`` is written ``--flag=value``.
    """
    words = list(sys.argv[1:] if argv is None else argv)
    overrides = [w for w in words if OVERRIDE_PATTERN.match(w)]
    args = parser.parse_args([w for w in words if not OVERRIDE_PATTERN.match(w)])
    args.overrides = list(getattr(args, "overrides", None) or []) + overrides
    return args
