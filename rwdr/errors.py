"""One-line errors for bad invocations (unknown key, wrong type, unknown option, bad value).

Hydra prints config errors over several lines (the message, ``full_key``, ``object_type``, a
hint about ``HYDRA_FULL_ERROR``). :func:`report_config_errors` condenses Hydra's, OmegaConf's and
rwdr's own :class:`~rwdr.config.ConfigError` to one line on stderr and exits with status 2. Any
other exception keeps its traceback. ``HYDRA_FULL_ERROR=1`` restores Hydra's own reporting.

:class:`UserPartError` carries what a part the user supplied (an env module, a Gymnasium id and
its kwargs) raised, so that it too becomes one line naming the part; an exception from rwdr's
own code is a bug and keeps its traceback.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator

from hydra.errors import HydraException
from omegaconf.errors import OmegaConfBaseException

from rwdr.config import ConfigError

EXIT_CONFIG_ERROR = 2
EXIT_RUN_ERROR = 3  # the run stopped (non-finite data, a full disk, its env raised); outputs kept
ERROR_FILE = "error.txt"  # a failed run's one-line reason in its folder, read by rwdr.report
_NOISE = (
    "full_key:",
    "object_type=",
    "reference_type=",
    "provider=",
    "set the environment",
    "to append to your config",
    "config search path",
    "hydra.",
)


def one_line(error: BaseException) -> str:
    """The informative lines of a (possibly chained) config error, joined on one line."""
    messages = []
    while error is not None:
        messages.append(str(error))
        error = error.__cause__
    parts, options, listing = [], [], False
    for line in "\n".join(messages).splitlines():
        text = line.strip()
        if not text or text.lower().startswith(_NOISE):
            continue
        if text.startswith("Available options in"):
            listing = True
            continue
        if listing and line.startswith(("\t", " ")):
            if not text.startswith("base_"):  # schemas, not options a user picks
                options.append(text)
            continue
        listing = False
        if text not in parts:
            parts.append(text.rstrip("."))
    if options:
        parts.append("available: " + ", ".join(options))
    return "; ".join(parts)


def first_line(error: BaseException) -> str:
    """``Type: the first line of its message`` (tracebacks and hints below it left out), with
    the line after it where the first one only announces it (ends with ``:``)."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    if not lines:
        return type(error).__name__
    text = f"{lines[0]} {lines[1]}" if lines[0].endswith(":") and len(lines) > 1 else lines[0]
    return f"{type(error).__name__}: {text}"


class UserPartError(RuntimeError):
    """A part the user supplied raised (``part``: what the config calls it, ``doing``: what rwdr
    asked of it): ``task.id 'mymod:Env': importing mymod raised ValueError: boom``. The original
    exception is its ``__cause__`` (``HYDRA_FULL_ERROR=1`` shows its traceback)."""

    def __init__(self, part: str, doing: str, error: BaseException):
        if isinstance(error, SystemExit):  # its code is all it says
            super().__init__(f"{part}: {doing} called sys.exit({error.code!r})")
        else:
            super().__init__(f"{part}: {doing} raised {first_line(error)}")


class RunFailed(RuntimeError):
    """A sweep job that stopped with a one-line reason (already printed and in error.txt)."""

    def __init__(self, message: str, code: int = EXIT_RUN_ERROR, others_ran: bool = True):
        super().__init__(message)
        self.code = code
        self.others_ran = others_ran  # False: a signal stopped the sweep before its end


def exit_with(error: BaseException | str, code: int = EXIT_CONFIG_ERROR) -> None:
    message = error if isinstance(error, str) else one_line(error)
    print(f"rwdr: error: {message}", file=sys.stderr)
    sys.exit(code)


def _condensing_run_and_report(func):
    try:
        return func()
    except RunFailed as error:  # a sweep's failed job, re-raised by Hydra after the others ran
        ran = " (the sweep's other jobs ran)" if error.others_ran else ""
        exit_with(f"{error}{ran}", error.code)
    except (ConfigError, HydraException, OmegaConfBaseException) as error:
        exit_with(error)
    except OSError as error:  # e.g. an output folder that cannot be made or written
        where = f"cannot write {error.filename}: " if error.filename else ""
        exit_with(f"{where}{error.strerror or error}")


@contextlib.contextmanager
def report_config_errors() -> Iterator[None]:
    """Route Hydra's error reporting through :func:`one_line` (unless HYDRA_FULL_ERROR=1)."""
    if os.environ.get("HYDRA_FULL_ERROR") == "1":
        yield
        return
    import hydra._internal.utils as hydra_utils  # Hydra's reporter; private, checked by a test

    original = hydra_utils.run_and_report
    hydra_utils.run_and_report = _condensing_run_and_report
    try:
        yield
    finally:
        hydra_utils.run_and_report = original
