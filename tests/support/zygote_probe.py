"""A module for tests/test_zygote.py to run as ``python -m tests.support.zygote_probe MODE``:
it prints what a fresh interpreter would show, then ends as MODE says."""

import os
import signal
import sys
import time

if __name__ == "__main__":
    mode = sys.argv[1]
    if mode == "sleep":
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    print(
        f"argv0={os.path.basename(sys.argv[0])} cwd={os.getcwd()} probe={os.environ.get('PROBE')}"
    )
    print(f"parent={os.getppid()}")  # the caller for a fresh interpreter, not for a forked one
    print("to stderr", file=sys.stderr)
    if mode == "exit":
        sys.exit(int(sys.argv[2]))
    if mode == "message":
        sys.exit("a message")
    if mode == "raise":
        raise ValueError("probe")
    if mode == "interrupt":
        raise KeyboardInterrupt
    if mode == "sleep":
        sys.stdout.flush()
        time.sleep(60)
