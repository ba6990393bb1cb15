"""Separate processes for ``python -m <module>`` without paying for their imports each time.

A fresh interpreter spends seconds importing torch, tensordict and torchrl before a test's run
starts (docs/usage.md, "Test time"). The zygote is one process per pytest worker that imports
``rwdr.train`` once and forks a child for each launch. The child is a separate process like a
fresh interpreter's: its own pid, exit status (negative when a signal killed it), signal
handlers, stdin/stdout/stderr, environment, working directory and ``sys.argv``, the
interpreter's exit (non-daemon threads joined, atexit handlers run, streams flushed), and it
dies alone. It starts in milliseconds.

What the children share is what the imports left: the hash seed and module-level state. Their
hash seed still differs from the pytest worker's, so a run here against one in the test's own
interpreter still compares two hash seeds. Tests of what a fresh interpreter imports, or of
variables read at import, use ``subprocess``: ``Popen`` falls back to it by itself when the
request's environment differs from the zygote's in a variable read at import (``IMPORT_TIME``).

    process = zygote.Popen([sys.executable, "-m", "rwdr.train", ...], stderr=subprocess.PIPE)
    result = zygote.run([...], capture_output=True, text=True, timeout=600)
"""

from __future__ import annotations

import atexit
import json
import os
import selectors
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PRELOAD = ("rwdr.train", "rwdr.report")
# Prefixes of environment variables that a module reads when it is imported (torch's thread
# pools, MuJoCo's GL backend, torchrl's log level, the interpreter's own): a request that
# changes one of them needs a fresh interpreter.
IMPORT_TIME = ("PYTHON", "TORCH", "OMP_", "MKL_", "OPENBLAS", "KMP_", "CUDA", "MUJOCO", "PYOPENGL")
IMPORT_TIME += ("RL_", "LD_", "GLOG", "TOKENIZERS", "NUMEXPR")
SET_BY_USERS = ("PYTHON", "MUJOCO", "PYOPENGL", "CUDA", "OMP_", "MKL_", "LD_")
_LENGTH = struct.Struct("!Q")


# -- the client: a Popen that asks the zygote for the process -------------------------------
class ForkedProcess:
    """The part of ``subprocess.Popen`` the tests use, for a child forked by the zygote."""

    def __init__(self, args, control: socket.socket, stdout, stderr, text: bool):
        self.args, self._control, self.returncode = args, control, None
        self._buffer = b""
        self.stdout = _reader(stdout, text)
        self.stderr = _reader(stderr, text)
        self._text = text
        self.pid = int(self._line(timeout=60).removeprefix("pid "))

    def _line(self, timeout: float | None) -> str:
        deadline = None if timeout is None else time.monotonic() + timeout
        while b"\n" not in self._buffer:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            self._control.settimeout(left)
            try:
                chunk = self._control.recv(4096)
            except (TimeoutError, BlockingIOError):
                raise subprocess.TimeoutExpired(self.args, timeout) from None
            if not chunk:
                raise RuntimeError(f"the test zygote stopped while it ran {self.args[:3]}")
            self._buffer += chunk
        line, self._buffer = self._buffer.split(b"\n", 1)
        return line.decode()

    def poll(self) -> int | None:
        if self.returncode is None:
            try:
                self.wait(timeout=0)
            except subprocess.TimeoutExpired:
                pass
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if self.returncode is None:
            status = int(self._line(timeout).removeprefix("status "))
            self.returncode = os.waitstatus_to_exitcode(status)
            self._control.close()
        return self.returncode

    def communicate(self, input=None, timeout: float | None = None):
        assert input is None, "the zygote's children read no stdin"
        deadline = None if timeout is None else time.monotonic() + timeout
        streams = {s: [] for s in (self.stdout, self.stderr) if s is not None}
        with selectors.DefaultSelector() as selector:
            for stream in streams:
                selector.register(stream.fileno(), selectors.EVENT_READ, stream)
            while selector.get_map():
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise subprocess.TimeoutExpired(self.args, timeout)
                for key, _ in selector.select(left):
                    chunk = os.read(key.fd, 65536)
                    if chunk:
                        streams[key.data].append(chunk)
                    else:
                        selector.unregister(key.fd)
        left = None if deadline is None else max(0.0, deadline - time.monotonic())
        self.wait(left)
        out = []
        for stream in (self.stdout, self.stderr):
            if stream is None:
                out.append(None)
                continue
            data = b"".join(streams[stream])
            stream.close()
            out.append(data.decode() if self._text else data)
        return tuple(out)

    def send_signal(self, signum: int) -> None:
        if self.returncode is None:
            os.kill(self.pid, signum)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for stream in (self.stdout, self.stderr):
            if stream is not None:
                stream.close()
        self.wait()


def _reader(fd, text):
    if fd is None:
        return None
    return os.fdopen(fd, "r" if text else "rb")


class _Zygote:
    """This worker's zygote, started on first use and stopped when the worker exits."""

    def __init__(self):
        self.process, self.path, self.env, self.started_with = None, None, None, None
        self.ready = False

    def start(self, env: dict) -> bool:
        """Whether the zygote runs, started with ``env`` on the first call."""
        if self.process is not None:
            return self.ready and self.process.poll() is None
        folder = tempfile.mkdtemp(prefix="rwdr-zygote-")
        self.path, self.env = os.path.join(folder, "socket"), dict(env)
        self.started_with = dict(env)
        self.process = subprocess.Popen(
            [sys.executable, "-m", "tests.support.zygote", self.path],
            cwd=ROOT,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
        )
        ready = self.process.stdout.readline()  # after the imports: what they set in os.environ
        atexit.register(self.stop)
        self.ready = ready.startswith(b"ready ")
        if self.ready:
            self.env.update(json.loads(ready.removeprefix(b"ready ")))
        else:
            self.stop()  # every launch then takes a fresh interpreter
        return self.ready

    def stop(self):
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            self.process.wait(timeout=30)

    def fork(self, args, cwd, env, fds) -> socket.socket:
        control = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        control.connect(self.path)
        request = json.dumps({"argv": list(args[1:]), "cwd": str(cwd), "env": env}).encode()
        socket.send_fds(control, [_LENGTH.pack(len(request))], fds)
        control.sendall(request)
        return control


_ZYGOTE = _Zygote()


def _needs_fresh_interpreter(args, env: dict) -> bool:
    """Whether the request sets a variable read at import to another value than the zygote's
    imports saw (a variable they set themselves, where the request has none, a fresh
    interpreter's imports would set the same way)."""
    if len(args) < 3 or args[0] != sys.executable or args[1] != "-m":
        return True
    if _ZYGOTE.env is None:
        return False  # the zygote starts with this environment
    changed = {k for k in env if env[k] != _ZYGOTE.env.get(k)}
    # one the request leaves out counts where no library sets it for itself at import
    removed = {k for k in _ZYGOTE.started_with if k not in env and k.startswith(SET_BY_USERS)}
    return any(k.startswith(IMPORT_TIME) for k in changed | removed)


def _open(spec, default_fd: int, closing: list) -> tuple[int, int | None]:
    """(the child's fd, our reading end or None) for a Popen stdout/stderr argument."""
    if spec is None:
        return default_fd, None
    if spec == subprocess.DEVNULL:
        fd = os.open(os.devnull, os.O_RDWR)
        closing.append(fd)
        return fd, None
    if spec == subprocess.PIPE:
        read, write = os.pipe()
        closing.append(write)
        return write, read
    return (spec if isinstance(spec, int) else spec.fileno()), None


def Popen(args, *, cwd=ROOT, env=None, stdout=None, stderr=None, text=False, **kwargs):
    """``subprocess.Popen(args, ...)`` for ``[sys.executable, "-m", module, ...]``, forked from
    the zygote; anything else, or an environment it cannot give, runs in a fresh interpreter."""
    env = dict(os.environ if env is None else env)
    if kwargs.get("stdin", subprocess.DEVNULL) == subprocess.DEVNULL:
        kwargs.pop("stdin", None)  # the forked child reads /dev/null; other stdins fall back
    if kwargs or _needs_fresh_interpreter(args, env) or not _ZYGOTE.start(env):
        return subprocess.Popen(
            args, cwd=cwd, env=env, stdout=stdout, stderr=stderr, text=text, **kwargs
        )
    closing = [os.open(os.devnull, os.O_RDONLY)]
    out, out_read = _open(stdout, 1, closing)
    err, err_read = (out, None) if stderr == subprocess.STDOUT else _open(stderr, 2, closing)
    try:
        control = _ZYGOTE.fork(args, cwd, env, [closing[0], out, err])
    finally:
        for fd in closing:
            os.close(fd)
    return ForkedProcess(list(args), control, out_read, err_read, text)


def run(args, *, capture_output=False, timeout=None, check=False, **kwargs):
    """``subprocess.run`` through ``Popen`` above."""
    if capture_output:
        kwargs.update(stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    process = Popen(args, **kwargs)
    try:
        out, err = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
        raise
    if check and process.returncode:
        raise subprocess.CalledProcessError(process.returncode, args, out, err)
    return subprocess.CompletedProcess(args, process.returncode, out, err)


# -- the server -----------------------------------------------------------------------------
def _receive(connection: socket.socket):
    header, fds, _, _ = socket.recv_fds(connection, _LENGTH.size, 3)
    (length,) = _LENGTH.unpack(header)
    data = b""
    while len(data) < length:
        data += connection.recv(length - len(data))
    return json.loads(data), fds


def _exit_code(exit_: SystemExit) -> int:
    """What the interpreter makes of ``sys.exit(code)``."""
    code = exit_.code
    if code is None:
        return 0
    if isinstance(code, int):
        return code & 0xFF
    print(code, file=sys.stderr)
    return 1


def _run_as_main(request: dict) -> int:
    """The child: ``python -m module args`` in this already-importing interpreter."""
    import builtins
    import runpy
    import threading
    import traceback
    import types

    os.chdir(request["cwd"])
    os.environ.clear()  # the request's, and what the imports set where it has nothing
    os.environ.update({**request["set_by_imports"], **request["env"]})
    module, *rest = request["argv"][1:]
    sys.argv = [module, *rest]  # runpy puts the module's file in argv[0]
    sys.path[0] = request["cwd"]  # -m puts the working directory first
    for name in [n for n in sys.modules if n == "tests" or n.startswith("tests.")]:
        del sys.modules[name]  # the zygote's own package: found on that path or not at all
    sys.modules.pop(module, None)  # -m runs the module's code as __main__, not its import
    main = types.ModuleType("__main__")  # a fresh interpreter's, not the zygote's globals
    main.__dict__["__builtins__"] = builtins
    sys.modules["__main__"] = main
    interrupted, code = False, 0
    try:
        # what `python -m` itself calls: the same argv[0], the same one-line error (and exit 1)
        # for a module that is not found
        runpy._run_module_as_main(module, alter_argv=True)
    except SystemExit as exit_:
        code = _exit_code(exit_)
    except KeyboardInterrupt:
        traceback.print_exc()
        interrupted = True
    except BaseException:
        traceback.print_exc()
        code = 1
    threading._shutdown()  # the interpreter's own exit: non-daemon threads, then atexit
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    if interrupted:  # an uncaught KeyboardInterrupt ends the interpreter by SIGINT
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGINT)
    return code


def _monitor(connection: socket.socket, listener: socket.socket, request: dict, fds) -> None:
    """Between the zygote and the child: forks it, tells the client its pid and its status."""
    child = os.fork()
    if child == 0:
        listener.close()
        connection.close()
        for target, fd in enumerate(fds):
            os.dup2(fd, target)
        for fd in fds:
            if fd > 2:
                os.close(fd)
        code = 1
        try:
            code = _run_as_main(request)
        finally:
            os._exit(code)
    for fd in fds:
        os.close(fd)
    connection.sendall(f"pid {child}\n".encode())
    _, status = os.waitpid(child, 0)
    try:
        connection.sendall(f"status {status}\n".encode())
    except OSError:
        pass  # the client is gone


def serve(path: str) -> None:
    import importlib

    before = dict(os.environ)
    for module in PRELOAD:
        importlib.import_module(module)
    set_by_imports = {k: v for k, v in os.environ.items() if before.get(k) != v}
    parent = os.getppid()
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(path)
    listener.listen(16)
    listener.settimeout(1.0)
    sys.stdout.write(f"ready {json.dumps(set_by_imports)}\n")
    sys.stdout.flush()
    while os.getppid() == parent:  # the worker that started us is alive
        try:
            while os.waitpid(-1, os.WNOHANG)[0]:  # reap finished monitors
                pass
        except ChildProcessError:
            pass
        try:
            connection, _ = listener.accept()
        except TimeoutError:
            continue
        connection.settimeout(None)
        request, fds = _receive(connection)
        request["set_by_imports"] = set_by_imports
        sys.stdout.flush()
        sys.stderr.flush()
        if os.fork() == 0:
            code = 1
            try:
                _monitor(connection, listener, request, fds)
                code = 0
            finally:
                os._exit(code)
        connection.close()
        for fd in fds:
            os.close(fd)


if __name__ == "__main__":
    serve(sys.argv[1])
