"""The test zygote (tests/support/zygote.py) gives what a fresh interpreter gives: exit status,
death by signal, streams, environment, working directory, argv, and a pid of its own."""

import os
import signal
import subprocess
import sys

import pytest

from tests.support import zygote
from tests.support.cli import ROOT, train_environment

PROBE = [sys.executable, "-m", "tests.support.zygote_probe"]
ENV = train_environment()  # the zygote's, as rwdr's tests launch it


def both(*args, **kwargs):
    """(the zygote's result, a fresh interpreter's result) for the same command; the first was
    forked (its parent is not this process), the second was not."""
    options = dict(capture_output=True, text=True, timeout=120, env={**ENV, "PROBE": "yes"})
    options.update(kwargs)
    ours, fresh = zygote.run([*PROBE, *args], **options), subprocess.run([*PROBE, *args], **options)
    parent = f"parent={os.getpid()}\n"
    assert parent not in ours.stdout, "the zygote fell back to a fresh interpreter"
    fresh.stdout = fresh.stdout.replace(parent, "")
    ours.stdout = "".join(
        line for line in ours.stdout.splitlines(True) if not line.startswith("parent=")
    )
    return ours, fresh


@pytest.mark.parametrize(
    "args", [["exit", "0"], ["exit", "3"], ["message"], ["raise"], ["interrupt"]]
)
def test_exit_status_and_streams_are_a_fresh_interpreters(args):
    ours, fresh = both(*args, cwd=ROOT)
    assert ours.returncode == fresh.returncode, (ours.stderr, fresh.stderr)
    assert ours.stdout == fresh.stdout and f"cwd={ROOT} " in ours.stdout
    assert "probe=yes" in ours.stdout and "argv0=zygote_probe.py" in ours.stdout
    # the same last line (a traceback's frames differ: runpy is called from elsewhere)
    assert ours.stderr.strip().splitlines()[-1] == fresh.stderr.strip().splitlines()[-1]


def test_the_working_directory_is_the_requests_and_modules_are_found_from_it(tmp_path):
    """From another folder, as from a fresh interpreter there, the repository's tests package
    is not importable (rwdr is: it is installed)."""
    ours, fresh = both("exit", "0", cwd=tmp_path)
    assert ours.returncode == fresh.returncode == 1
    assert ours.stderr == fresh.stderr and "No module named 'tests'" in ours.stderr
    ours = zygote.run([sys.executable, "-m", "rwdr.train", "--help"], cwd=tmp_path, env=ENV,
                      capture_output=True, text=True, timeout=120)  # fmt: skip
    assert ours.returncode == 0 and "Configuration groups" in ours.stdout


def test_interrupt_ends_by_sigint_and_a_signal_reaches_the_child():
    ours, _ = both("interrupt")
    assert ours.returncode == -signal.SIGINT
    process = zygote.Popen([*PROBE, "sleep"], stdout=subprocess.PIPE, text=True, env=ENV)
    assert isinstance(process, zygote.ForkedProcess) and process.pid != os.getpid()
    assert process.stdout.readline().startswith("argv0=")  # it is running
    assert process.poll() is None
    process.send_signal(signal.SIGTERM)
    assert process.wait(timeout=60) == 143
    process = zygote.Popen([*PROBE, "sleep"], stdout=subprocess.DEVNULL, env=ENV)
    with pytest.raises(subprocess.TimeoutExpired):
        process.wait(timeout=0.2)
    process.kill()
    assert process.wait(timeout=60) == -signal.SIGKILL


def test_an_import_time_variable_gets_a_fresh_interpreter():
    env = {**ENV, "OMP_NUM_THREADS": "3"}
    process = zygote.Popen([*PROBE, "exit", "0"], env=env, stdout=subprocess.DEVNULL)
    assert isinstance(process, subprocess.Popen)
    assert process.wait(timeout=120) == 0
