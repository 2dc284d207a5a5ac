"""Ctrl-C (SIGINT) and SIGTERM: stop now, cleanly, with one line, exit 128 + signal.

Why not Python's default ``KeyboardInterrupt``: Python runs signal handlers only when
the main thread returns to the interpreter, which it does not while XLA compiles or
runs a chunk (minutes), and a ``KeyboardInterrupt`` unwinding through JAX during a
compile was followed by a segfault at interpreter shutdown (issue 10, 3 of 3 times).

Instead, while :func:`handling` is active the signal's C-level handler wakes a watcher
thread (``signal.set_wakeup_fd``), which needs only the GIL, released by XLA while it
compiles and runs. The watcher waits for any :func:`critical` section (the rename that
publishes a file, the swap of two folders) to end and blocks new ones, removes the
temporaries registered with :func:`discard_on_interrupt`, prints the command's one
line (how to resume) and ends the process with ``os._exit(128 + signum)``: 130 for
SIGINT, 143 for SIGTERM, without running the runtime's teardown. Everything on disk is
then what a SIGKILL at that moment would leave, which the folder protocol survives by
design (:mod:`hmc_jax.campaign.folder`), minus the temporaries.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import signal
import sys
import threading
from pathlib import Path
from typing import Callable

SIGNALS = (signal.SIGINT, signal.SIGTERM)

_critical = threading.RLock()
_discard: set[Path] = set()
_message: list[Callable[[int], str]] = [lambda signum: ""]
_newline = [False]
_on_stop: list[Callable[[], None]] = []


@contextlib.contextmanager
def critical():
    """A section an interrupt waits for (short: a rename, a folder swap)."""
    with _critical:
        yield


def discard_on_interrupt(path: Path) -> None:
    """Remove ``path`` (a temporary file or folder) if the command is interrupted."""
    _discard.add(Path(path))


def keep(path: Path) -> None:
    """Forget a path registered with :func:`discard_on_interrupt`."""
    _discard.discard(Path(path))


def discardable() -> set[Path]:
    return set(_discard)


def set_message(message: Callable[[int], str], after_progress_bar: bool = False) -> None:
    """The line printed on an interrupt, built when it happens: ``message(signum)``;
    ``after_progress_bar``: start it on a new line (a bar's line has no end)."""
    _message[0] = message
    _newline[0] = after_progress_bar


def on_stop(callback: Callable[[], None]) -> None:
    """Call ``callback()`` when an interrupt stops the process (e.g. end worker processes)."""
    if callback not in _on_stop:
        _on_stop.append(callback)


def exit_code(signum: int) -> int:
    return 128 + int(signum)


def _stop(signum: int) -> None:
    _critical.acquire()  # wait for a rename in progress; none starts after this
    for p in list(_discard):
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
    for callback in _on_stop:
        try:
            callback()
        except Exception:  # noqa: BLE001 - the exit must happen whatever a callback does
            pass
    try:
        line = _message[0](signum)
    except Exception as exc:  # noqa: BLE001 - the exit must happen whatever the message does
        line = f"(could not describe the folder: {exc})"
    name = signal.Signals(signum).name
    sys.stderr.write(("\n" if _newline[0] else "") + f"hmc-jax: interrupted by {name}" + (f"; {line}" if line else "") + "\n")
    sys.stderr.flush()
    os._exit(exit_code(signum))


@contextlib.contextmanager
def handling(message: Callable[[int], str] | None = None):
    """Within this block SIGINT/SIGTERM stop the process as described above.

    Only in the main thread (elsewhere, e.g. a notebook's worker thread, the block
    changes nothing). The previous handlers are restored on exit.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    if message is not None:
        set_message(message)
    r, w = os.pipe()
    os.set_blocking(w, False)

    def watch():
        while True:
            try:
                b = os.read(r, 1)
            except OSError:
                return
            if not b:
                return
            if b[0] in SIGNALS:
                _stop(b[0])

    old = {s: signal.signal(s, lambda signum, frame: None) for s in SIGNALS}
    old_fd = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    t = threading.Thread(target=watch, name="hmc-jax-interrupt", daemon=True)
    t.start()
    try:
        yield
    finally:
        signal.set_wakeup_fd(old_fd)
        for s, h in old.items():
            signal.signal(s, h)
        os.close(w)
        t.join(timeout=5)
        os.close(r)
