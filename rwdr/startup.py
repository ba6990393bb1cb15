"""A signal while ``python -m rwdr.train`` starts (importing torch, TorchRL, Hydra) is one line
and its exit status, not a KeyboardInterrupt traceback (docs/reliability.md, "Signals").

Installed by ``rwdr/__init__.py`` only while ``python -m rwdr.train`` locates its module
(``sys.argv[0]`` is ``-m`` then), so importing rwdr as a library changes no handler. Nothing is
written before rwdr.train's own code runs, so the process ends at once; rwdr.train replaces the
handlers with its own before Hydra makes the run folder.
"""

from __future__ import annotations

import os
import signal
import sys


def _interrupted(signum, frame) -> None:
    name = signal.Signals(signum).name
    line = f"rwdr: error: interrupted by {name} while starting; nothing was written\n"
    os.write(2, line.encode())
    os._exit(128 + signum)  # no traceback of the import it cut short, nothing else to save


def install() -> None:
    command = list(getattr(sys, "orig_argv", []))
    module = command[command.index("-m") + 1 :][:1] if "-m" in command else []
    if sys.argv[:1] == ["-m"] and module == ["rwdr.train"]:
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, _interrupted)
