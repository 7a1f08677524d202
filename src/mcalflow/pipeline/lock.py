"""One run per output directory: an advisory lock file held for the whole run.

Two runs writing the same catalog would each do all the work and race on the same
parts. The lock is ``DIR/.mcalflow.lock`` held with ``flock`` (released by the kernel
when the process dies, so a killed run never leaves a stale lock); the file records the
holder's pid, host and start time for the refusal message. Re-entrant within a process,
so the CLI can take it before the cluster starts and :func:`run_survey` again inside.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import time
from collections.abc import Iterator

from mcalflow.errors import OutputDirError, RunLockedError

LOCK_NAME = ".mcalflow.lock"

_held: dict[str, int] = {}  # realpath of the run directory -> open lock file descriptor


def prepare_out_dir(out: str) -> str:
    """Create ``out`` if needed and check it is a writable directory.

    Raises
    ------
    OutputDirError
        Naming the directory and the reason (a file in the way, permission, read-only
        file system, ...).
    """
    try:
        os.makedirs(out, exist_ok=True)
    except FileExistsError:
        raise OutputDirError(f"--out {out} exists and is not a directory") from None
    except OSError as err:
        raise OutputDirError(f"cannot create the output directory {out}: "
                             f"{err.strerror or err}") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise OutputDirError(f"the output directory {out} is not writable")
    return out


@contextlib.contextmanager
def run_lock(out: str) -> Iterator[None]:
    """Hold the lock of run directory ``out`` (created if needed) for the ``with`` block.

    Raises
    ------
    RunLockedError
        When another process holds it, naming its pid and host.
    OutputDirError
        When ``out`` cannot be created or written.
    """
    prepare_out_dir(out)
    key = os.path.realpath(out)
    if key in _held:  # this process holds it already
        yield
        return
    path = os.path.join(out, LOCK_NAME)
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
        raise OutputDirError(f"cannot write to the output directory {out}: "
                             f"{err.strerror or err}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "unknown process"
        os.close(fd)
        raise RunLockedError(f"{out} is in use by another mcalflow run ({holder}); wait for "
                             "it to finish or use another --out directory") from None
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, (f"pid {os.getpid()} on {socket.gethostname()}, started "
                       f"{time.strftime('%Y-%m-%d %H:%M:%S %Z')}\n").encode(), 0)
    except OSError as err:
        os.close(fd)
        raise OutputDirError(f"cannot write to the output directory {out}: "
                             f"{err.strerror or err}") from None
    _held[key] = fd
    try:
        yield
    finally:
        del _held[key]
        os.close(fd)  # closing the descriptor releases the flock
