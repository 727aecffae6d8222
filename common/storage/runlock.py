"""One run at a time in a run folder: an exclusive ``flock`` on ``<run folder>/.lock``.

Two ``nsres run`` (or ``nsres master``) of the same run id and out dir would both append to
its metrics, checkpoints and archive. Whoever starts a run holds the lock until it ends; a
second start is refused at once, naming the holder's pid. ``nsres run`` takes it before it
checks the folder and hands the same open file to its master (``RUN_LOCK_ENV``), so the lock
is held while either of them lives; a master started alone takes it itself. The kernel drops
the lock when its last holder exits, however it exits, so a crash leaves nothing to clean.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import socket
from collections.abc import Iterator
from pathlib import Path

from common.config import ConfigError
from common.storage.runfiles import make_dirs

__all__ = ["LOCK_NAME", "RUN_LOCK_ENV", "RunInUse", "held_lock", "run_lock"]

log = logging.getLogger("nsres.run")

LOCK_NAME = ".lock"
"""The lock file's name in the run folder."""

RUN_LOCK_ENV = "NSRES_RUN_LOCK"
"""The descriptor of the lock ``nsres run`` holds, in its master's environment."""


class RunInUse(ConfigError):
    """Another process holds the run folder's lock."""


def _holder(fd: int) -> str:
    """Who the lock file names ("pid N on HOST", as its holder wrote it), or "pid ?"."""
    with contextlib.suppress(OSError, ValueError, IndexError):
        pid, host = os.pread(fd, 300, 0).decode().split()[:2]
        return f"pid {int(pid)} on {host}"
    return "pid ?"


def _same_file(fd: int, path: Path) -> bool:
    """Whether the open descriptor fd is the file at path."""
    try:
        mine, there = os.fstat(fd), os.stat(path)
    except OSError:
        return False
    return (mine.st_dev, mine.st_ino) == (there.st_dev, there.st_ino)


def held_lock(root: str | Path) -> int | None:
    """The inherited descriptor of root's lock (``RUN_LOCK_ENV``), if this process has one."""
    value = os.environ.get(RUN_LOCK_ENV, "")
    if not value.isdigit() or not _same_file(int(value), Path(root) / LOCK_NAME):
        return None
    return int(value)


@contextlib.contextmanager
def run_lock(root: str | Path, run_id: str, inherited: int | None = None) -> Iterator[int]:
    """Hold the run folder's lock for the block; its descriptor is yielded (to hand on).

    ``inherited``: the descriptor of the same lock, opened by the process that started this
    one, which holds it already. Raises ``RunInUse`` if another process holds it. A folder
    this call had to make is removed again if the block fails while it holds only the lock.
    """
    root = Path(root)
    created = _make(root)
    fd = inherited if inherited is not None else _open(root / LOCK_NAME)
    _take(fd, root, run_id)
    if inherited is None:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {socket.gethostname()}\n".encode(), 0)
    try:
        yield fd
    except BaseException:
        if created and sorted(p.name for p in root.iterdir()) == [LOCK_NAME]:
            (root / LOCK_NAME).unlink()
            root.rmdir()
        raise
    finally:
        with contextlib.suppress(OSError):
            os.close(fd)


def _make(root: Path) -> bool:
    """Make the run folder if it is missing; whether it was."""
    created = not root.exists()
    if blocker := next((p for p in (root, *root.parents) if p.exists() and not p.is_dir()), None):
        raise ConfigError(f"run.out_dir: cannot make the run folder {root}: {blocker} is a file")
    try:
        make_dirs(root)
    except OSError as err:
        raise ConfigError(
            f"run.out_dir: cannot write the run folder {root}: {err.strerror or err}"
        ) from None
    return created


def _take(fd: int, root: Path, run_id: str) -> None:
    """flock fd exclusively, at once (a no-op on an inherited, held lock), or raise RunInUse
    naming the holder; on a filesystem without locks, warn and go on."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = _holder(fd)
        os.close(fd)
        raise RunInUse(
            f"run.run_id {run_id!r}: {root} is in use by another nsres ({holder}); wait for"
            " that run to end, or choose another --run-id or --out-dir"
        ) from None
    except OSError as err:  # some network mounts
        log.warning("run %s: %s cannot be locked (%s); nothing stops a second start of this"
                    " run", run_id, root / LOCK_NAME, err.strerror or err)  # fmt: skip


def _open(path: Path) -> int:
    """The lock file, opened for writing (NFS locks need it), made if missing."""
    try:
        return os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as err:
        raise ConfigError(
            f"run.out_dir: cannot lock the run folder {path.parent}: {err.strerror or err}"
        ) from None
