"""Child processes that end with the bikectl command that started them (docs/host.md, "Child processes").

bikectl's commands start children: the virtual UNO (`vuno`, `hil`, `demo`, the virtual bike), avrdude
(`flash`, `demo`) and PlatformIO builds. None may outlive its command, however the command ends: a normal
return, an exception, Ctrl-C (SIGINT), SIGTERM (`timeout`, a service manager, a test's terminate()) or
SIGHUP (the terminal closed). Python's default for SIGTERM and SIGHUP ends the process at once without
running a single `finally`, which is how `bikectl vuno` used to leave its simulator running, orphaned. So:

- `signals_raise()` (the CLI's `command_scope()` calls it first): SIGTERM and SIGHUP raise `Terminated`, a KeyboardInterrupt,
  in the main thread, so every `finally` and `with` closes its children as on Ctrl-C; SIGINT gets Python's
  own KeyboardInterrupt handler. A signal the caller chose to ignore (`nohup`, a shell's background job)
  stays ignored. Only the first signal raises: a second one during the clean-up does not abort it.
- `popen(...)` / `run(...)`: subprocess.Popen / subprocess.run whose child is registered, starts in a
  session (process group) of its own and, on Linux, gets PR_SET_PDEATHSIG = SIGTERM when spawned from a
  single-threaded process (the kernel stops it when bikectl dies without running anything: SIGKILL, a
  crash; preexec_fn is not safe in a threaded process, where the next two layers remain).
- `stop_all()` (`command_scope()` runs it on every way out for the children started inside it, and atexit
  for library use) stops each registered child still running: SIGTERM to its process group, then SIGKILL
  after a grace period. `stop(proc)` does the same for one.

Use: `from bikectl.children import popen, run, stop`; a command's `run(args)` needs nothing else, the CLI
has installed the rest.
"""
from __future__ import annotations

import atexit
import contextlib
import ctypes
import ctypes.util
import os
import signal
import subprocess
import sys
import threading
import time
import weakref

GRACE_S = 5.0     # from SIGTERM to SIGKILL (the vuno saves its flash and EEPROM files on SIGTERM)

_children: "weakref.WeakSet[subprocess.Popen]" = weakref.WeakSet()
_lock = threading.Lock()
_signalled = None   # the first signal received by signals_raise's handler


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP arrived: unwinds like Ctrl-C, so `finally` blocks stop what they started."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise(signum, frame):
    global _signalled
    if _signalled is not None:
        return        # already unwinding: let the clean-up finish
    _signalled = signum
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise Terminated(signum)


def signals_raise() -> dict:
    """SIGTERM, SIGHUP and SIGINT raise in the main thread (Terminated / KeyboardInterrupt) unless they are
    ignored by the caller's choice. Call from the main thread, before starting children. Returns the
    handlers it replaced."""
    global _signalled
    _signalled = None
    old = {}
    if threading.current_thread() is not threading.main_thread():
        return old
    for s in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT):
        h = signal.getsignal(s)
        if h is not signal.SIG_IGN:
            old[s] = h
            signal.signal(s, _raise)
    return old


@contextlib.contextmanager
def command_scope():
    """What the CLI runs a command in: signals raise (signals_raise), and on the way out every child
    started inside is stopped and the previous signal handlers come back. Children that existed before
    (a caller's own, when main() is called in-process) are left alone."""
    with _lock:
        before = set(_children)
    old = signals_raise()
    try:
        yield
    finally:
        try:
            stop_all(exclude=before)
        finally:
            for s, h in old.items():
                signal.signal(s, h)


def exit_code(exc: BaseException) -> int:
    """The shell's convention for a death by signal: 128 + the signal number."""
    return 128 + (exc.signum if isinstance(exc, Terminated) else signal.SIGINT)


_libc = None
if sys.platform.startswith("linux"):
    try:
        _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError:
        _libc = None
_PR_SET_PDEATHSIG = 1


def _die_with_parent(parent_pid: int):
    def preexec():
        _libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        if os.getppid() != parent_pid:   # the parent died before the prctl: nobody to outlive
            os._exit(1)
    return preexec


def popen(args, **kwargs) -> subprocess.Popen:
    """subprocess.Popen that never outlives bikectl (module docstring). Takes Popen's arguments;
    start_new_session defaults to True (the child's whole process group is stopped)."""
    kwargs.setdefault("start_new_session", True)
    if _libc is not None and "preexec_fn" not in kwargs and threading.active_count() == 1:
        kwargs["preexec_fn"] = _die_with_parent(os.getpid())
    proc = subprocess.Popen(args, **kwargs)
    proc.bikectl_group = bool(kwargs["start_new_session"])   # its pid is its process group's id
    with _lock:
        _children.add(proc)
    return proc


def _exited(proc: subprocess.Popen) -> bool:
    """True once the child has exited, without reaping it: an unreaped child keeps its pid, so its
    process group id cannot go to another process while we signal the group."""
    try:
        return os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None
    except ChildProcessError:   # reaped already (by Popen.wait/poll elsewhere)
        return True


def _signal(proc: subprocess.Popen, sig: int) -> None:
    try:
        if getattr(proc, "bikectl_group", False):
            os.killpg(proc.pid, sig)
        else:
            os.kill(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def stop(proc: subprocess.Popen, grace: float = GRACE_S) -> int:
    """Stop one child and what it started in its process group: SIGTERM, SIGKILL after `grace` s, and
    SIGKILL to the group's stragglers (a build's compilers) once the child itself has ended."""
    if proc.returncode is None:          # not reaped: its pid, and so its group id, are still ours
        if not _exited(proc):
            _signal(proc, signal.SIGTERM)
            deadline = time.monotonic() + grace
            while not _exited(proc):
                if time.monotonic() > deadline:
                    _signal(proc, signal.SIGKILL)
                    break
                time.sleep(0.01)
        if getattr(proc, "bikectl_group", False):
            _signal(proc, signal.SIGKILL)   # the group's members other than the (exited) child
    proc.wait()
    return proc.returncode


def stop_all(grace: float = GRACE_S, exclude=()) -> None:
    """Stop every registered child still running but those in `exclude` (command_scope's way out; atexit)."""
    with _lock:
        procs = [p for p in _children if p not in exclude]
    for p in procs:
        if p.poll() is None:
            _signal(p, signal.SIGTERM)
    for p in procs:
        stop(p, grace)


def run(args, *, timeout=None, input=None, check=False, **kwargs) -> subprocess.CompletedProcess:
    """subprocess.run through popen(): on a timeout, an exception or a signal the child's process group is
    stopped before the exception goes on."""
    if input is not None:
        kwargs["stdin"] = subprocess.PIPE
    proc = popen(args, **kwargs)
    try:
        out, err = proc.communicate(input, timeout=timeout)
    except BaseException:
        stop(proc, grace=1.0)
        raise
    if check and proc.returncode:
        raise subprocess.CalledProcessError(proc.returncode, args, out, err)
    return subprocess.CompletedProcess(args, proc.returncode, out, err)


atexit.register(stop_all)
