"""The compiler's watchdog: a tiny child process that runs one command (the C++
compiler, or a probe of it) and kills it, with everything it started, when a time limit
passes or when the process that asked for it dies.

Why a separate process. The compiler must not outlive the build: a Python process
killed half-way through ``track_newton.cc`` (a SIGKILL, an OOM kill, a Dask worker
restarted) would otherwise leave ``cc1plus`` running for a minute, writing into the
cache folder, holding nothing. The process that builds has JAX's threads, so it cannot
use ``preexec_fn`` (nor fork on its own) to set up the compiler; and a process that is
SIGKILLed runs no clean-up at all. So the builder starts this file with
``subprocess`` (spawn semantics: ``python -I -S`` runs it in ~10 ms, importing only the
standard library), and this process starts the command in a process group of its own
and polls: every 5 ms at first, then every 0.2 s, it checks whether the command ended,
whether the time limit passed, and whether its parent is still the process that started
it (``os.getppid()``: a dead parent's children are reparented). On a timeout, on the
parent's death and on SIGTERM/SIGINT/SIGHUP it SIGKILLs the command's whole group (the
compiler driver and its ``cc1plus``, ``as``, ``ld``), so nothing it started is left.

Usage: ``python -I -S _watchdog.py PARENT_PID TIMEOUT_S -- COMMAND...``; standard
input, output and error are passed on to the command. Exit status: the command's
(128 + n when a signal n ended it), :data:`TIMED_OUT` when the time limit passed
(as ``timeout(1)``), :data:`ORPHANED` when the parent died, 127 when the command could
not be started.
"""
import os
import signal
import subprocess
import sys
import time

TIMED_OUT = 124
ORPHANED = 125
NOT_STARTED = 127


def _kill_group(pgid: int) -> None:
    try:
        os.killpg(pgid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):  # the group is gone already
        pass


def _exited(pid: int) -> bool:
    """Whether ``pid`` ended, leaving it unreaped (a zombie keeps its process-group id
    reserved, so the group kill that follows can hit no unrelated process)."""
    return os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None


def run(parent: int, timeout: float, cmd: list) -> int:
    proc = None

    def stop(signum, frame):
        if proc is not None:
            _kill_group(proc.pid)
            proc.wait()
        os._exit(128 + signum)

    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, stop)
    if os.getppid() != parent:  # the parent died before this process started
        return ORPHANED
    try:
        proc = subprocess.Popen(cmd, start_new_session=True)  # its own process group
    except OSError as exc:
        print(f"hmc_jax watchdog: cannot run {cmd[0]}: {exc}", file=sys.stderr, flush=True)
        return NOT_STARTED
    deadline = time.monotonic() + timeout
    pause = 0.005
    while not _exited(proc.pid):
        if os.getppid() != parent:
            _kill_group(proc.pid)
            proc.wait()
            return ORPHANED
        if time.monotonic() > deadline:
            _kill_group(proc.pid)
            proc.wait()
            print(f"hmc_jax watchdog: stopped after {timeout:g} s (the time limit)",
                  file=sys.stderr, flush=True)
            return TIMED_OUT
        time.sleep(pause)
        pause = min(2 * pause, 0.2)
    _kill_group(proc.pid)  # anything the command left running in its group
    rc = proc.wait()
    return rc if rc >= 0 else 128 - rc


if __name__ == "__main__":
    if len(sys.argv) < 5 or sys.argv[3] != "--":
        sys.exit(f"usage: {sys.argv[0]} PARENT_PID TIMEOUT_S -- COMMAND...")
    sys.exit(run(int(sys.argv[1]), float(sys.argv[2]), sys.argv[4:]))
