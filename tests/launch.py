"""Launch a script of the checkout as the command line would, but forked from the test process.

Most of the suite's time used to be interpreter start-up: every recipe launch imported torch, tensordict
(which imports ``torch._dynamo``), torchrl and Hydra again, about 10 s on a loaded CI core, for a run that
then trains for one or two seconds. :func:`run` takes the same arguments as :func:`subprocess.run` and, for
``[sys.executable, <a .py file of this checkout>, *args]``, forks this already-imported process instead: the
child sets ``sys.argv``, the working directory and the environment as the command would, points its
stdout/stderr at files of its own and executes the script with :mod:`runpy` as ``__main__``. It is a real
process (its own pid, SIGKILL-able, its exit status read by ``waitpid``), so kill-and-resume tests work as
before.

What a fork does not redo is the import: settings read while importing (``RL_WARNINGS``, ``OMP_NUM_THREADS``,
``PYTHONPATH`` beyond the path itself) keep the test process's values. A command whose environment changes one
of those, any other command, and every command when ``TORCHRL_SAFE_TEST_SUBPROCESS=1`` is set, runs as a real
subprocess. The child ends with ``os._exit`` once the script returns: it flushes its streams and logging, but
runs no ``atexit`` handler (those of the test process are not its own). ``tests/test_launch.py`` checks that a
forked run and a real subprocess produce the same files.
"""

from __future__ import annotations

import io
import logging
import os
import runpy
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FORCE_SUBPROCESS = "TORCHRL_SAFE_TEST_SUBPROCESS"
# Read by a library at import time: a command that changes one of these needs a fresh interpreter.
IMPORT_TIME_VARS = ("RL_WARNINGS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "PYTHONHASHSEED", "MUJOCO_GL",
                    "PYTORCH_JIT", "TORCH_LOGS")


def _script(cmd, cwd=None) -> Path | None:
    """The script ``python <script> ...`` runs (a relative path read from ``cwd``), or None for another command."""
    cmd = [str(c) for c in cmd]
    if len(cmd) < 2 or cmd[0] != sys.executable or not cmd[1].endswith(".py"):
        return None
    return (Path(cwd or os.getcwd()) / cmd[1]).resolve()


def forkable(cmd, env=None, cwd=None) -> bool:
    """Whether ``cmd`` can be forked: ``python <script of this checkout> ...`` with no import-time setting changed."""
    if os.environ.get(FORCE_SUBPROCESS) == "1" or not hasattr(os, "fork"):
        return False
    script = _script(cmd, cwd)
    if script is None or REPO not in script.parents or not script.is_file():
        return False
    if env is not None:
        for key in IMPORT_TIME_VARS:
            if env.get(key) != os.environ.get(key):
                return False
    return True


def _child(cmd, cwd, env, out_fd: int, err_fd: int) -> None:
    """In the forked child: become ``python script args...`` and exit with its status (never returns)."""
    code = 1
    try:
        os.dup2(out_fd, 1)
        os.dup2(err_fd, 2)
        err_streams = {id(sys.stderr), id(sys.__stderr__)}
        old_streams = err_streams | {id(sys.stdout), id(sys.__stdout__)}
        sys.stdout = io.TextIOWrapper(io.FileIO(1, "w", closefd=False), line_buffering=True)
        sys.stderr = io.TextIOWrapper(io.FileIO(2, "w", closefd=False), line_buffering=True)
        # Handlers made at import time still hold the test process's (captured) streams.
        loggers = [logging.getLogger(), *(lg for lg in logging.Logger.manager.loggerDict.values()
                                           if isinstance(lg, logging.Logger))]
        for lg in loggers:
            for h in lg.handlers:
                if isinstance(h, logging.StreamHandler) and id(h.stream) in old_streams:
                    h.setStream(sys.stderr if id(h.stream) in err_streams else sys.stdout)
        if cwd is not None:
            os.chdir(cwd)
        if env is not None:
            os.environ.clear()
            os.environ.update(env)
        script = str(_script(cmd))  # relative to cwd, which the child is in now
        extra = [p for p in (env or os.environ).get("PYTHONPATH", "").split(os.pathsep) if p]
        sys.path[:] = [os.path.dirname(script), *extra, *(p for p in sys.path[1:] if p not in extra)]
        sys.argv = [cmd[1], *cmd[2:]]
        try:
            from hydra.core.global_hydra import GlobalHydra

            GlobalHydra.instance().clear()
        except ImportError:
            pass
        signal.signal(signal.SIGINT, signal.default_int_handler)
        try:
            runpy.run_path(script, run_name="__main__")
            code = 0
        except SystemExit as exit_:
            if exit_.code is None:
                code = 0
            elif isinstance(exit_.code, int):
                code = exit_.code
            else:
                print(exit_.code, file=sys.stderr)
                code = 1
        except BaseException:  # noqa: BLE001 - the interpreter's own behaviour: traceback, status 1
            traceback.print_exc()
            code = 1
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
    finally:
        os._exit(code)


class Forked:
    """A forked script: ``pid``, ``poll()``, ``wait(timeout)``, ``kill()``, then ``stdout`` / ``stderr`` as text."""

    def __init__(self, cmd, cwd=None, env=None):
        self.args = [str(c) for c in cmd]
        self._files = [tempfile.TemporaryFile() for _ in range(2)]
        sys.stdout.flush()
        sys.stderr.flush()
        self.pid = os.fork()
        if self.pid == 0:
            _child(self.args, cwd, env, *(f.fileno() for f in self._files))
        self.returncode = None

    def poll(self):
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout=None):
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() > deadline:
                self.kill()
                raise subprocess.TimeoutExpired(self.args, timeout, *self._read())
            time.sleep(0.01)
        return self.returncode

    def kill(self):
        if self.returncode is None:
            os.kill(self.pid, signal.SIGKILL)
            self.wait()

    def _read(self):
        out = []
        for f in self._files:
            f.seek(0)
            out.append(f.read().decode(errors="replace"))
        return out

    @property
    def stdout(self) -> str:
        return self._read()[0]

    @property
    def stderr(self) -> str:
        return self._read()[1]


class _Subprocess:
    """A real subprocess with :class:`Forked`'s interface (its output goes to files, read as text)."""

    def __init__(self, cmd, cwd=None, env=None):
        self.args = [str(c) for c in cmd]
        self._files = [tempfile.TemporaryFile() for _ in range(2)]
        self._proc = subprocess.Popen(self.args, cwd=cwd, env=env, stdout=self._files[0], stderr=self._files[1])
        self.pid = self._proc.pid

    def poll(self):
        return self._proc.poll()

    def wait(self, timeout=None):
        return self._proc.wait(timeout)

    def kill(self):
        self._proc.kill()
        self._proc.wait()

    @property
    def returncode(self):
        return self._proc.returncode

    _read = Forked._read
    stdout = Forked.stdout
    stderr = Forked.stderr


def start(cmd, cwd=None, env=None):
    """Start ``cmd`` in the background, forked when :func:`forkable`: ``pid``, ``poll()``, ``wait()``, ``kill()``,
    and ``stdout`` / ``stderr`` (text, read when asked)."""
    return Forked(cmd, cwd=cwd, env=env) if forkable(cmd, env, cwd) else _Subprocess(cmd, cwd=cwd, env=env)


def run(cmd, *, capture_output=True, text=True, timeout=None, cwd=None, env=None, check=False):
    """:func:`subprocess.run` for the suite's commands, forked when :func:`forkable`; returns a ``CompletedProcess``."""
    if not forkable(cmd, env, cwd):
        return subprocess.run([str(c) for c in cmd], capture_output=capture_output, text=text, timeout=timeout,
                              cwd=cwd, env=env, check=check)
    proc = Forked(cmd, cwd=cwd, env=env)
    try:
        proc.wait(timeout)
    except BaseException:
        proc.kill()
        raise
    done = subprocess.CompletedProcess(proc.args, proc.returncode, proc.stdout, proc.stderr)
    if check:
        done.check_returncode()
    return done
