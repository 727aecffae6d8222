"""The noise table in a file, mapped read-only, so that the processes of one machine share one
copy of it (what the published code's ``SharedNoiseTable`` does, es_distributed/es.py).

A table is 4 × size bytes, 128 MB at the default 2**25, and every worker and the master use
all of it: sixteen workers on a host held sixteen copies. Here the first process to need
(seed, size) draws it and writes ``noise-<seed>-<size>.f32`` into the cache folder (under a
temporary name, then renamed, while it holds the folder's lock, so the others wait for it
instead of drawing it too). Every process then maps that file, and the kernel keeps one copy
in its page cache.

A file found in the folder (not the one a process has just written) is used only if it holds
exactly the seed's table: its size, and every value compared with a fresh draw, ``CHUNK``
values at a time (the same numpy draws as ``noise_values``, in pieces: about 0.5 s for
2**25, and a few MB of memory). Otherwise it is drawn and written
again, so a file cut short, spoiled on disk or written by other code changes no result.
The folder keeps the tables used last, at most ``KEEP_FILES`` of them and ``KEEP_BYTES``
besides the newest. Whatever goes wrong with the folder (unwritable, full, gone), the table
is drawn in memory as it is without a cache, with a warning: its values are the same either
way.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import mmap
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from common.algorithm.noise import NoiseTable, noise_values

__all__ = ["CACHE_ENV", "CHUNK", "KEEP_BYTES", "KEEP_FILES", "cache_folder", "drawn", "noise_table"]

log = logging.getLogger("nsres.noise")

CACHE_ENV = "NSRES_NOISE_CACHE"
"""The variable (and, as ``--noise-cache``, the option) naming the cache folder, or ``off``."""

KEEP_FILES = 8
"""Most tables the folder keeps; the least recently used beyond these are removed (a process
that maps one keeps its copy)."""

KEEP_BYTES = 2 * 2**30
"""Most bytes of tables the folder keeps besides the one just written (16 at the default
size): a master announcing runs of ever new noise seeds fills no more disk than this."""

STALE_S = 600.0
"""Age after which a temporary file in the folder is a killed writer's, and removed."""

CHUNK = 2**20
"""Values drawn, written or compared at a time (4 MB)."""


def cache_folder(value: str | None = None) -> Path | None:
    """The cache folder ``value`` names (default: ``$NSRES_NOISE_CACHE``, else
    ``$XDG_CACHE_HOME/nsres``, else ``~/.cache/nsres``); None for ``off`` or without a home."""
    value = os.environ.get(CACHE_ENV, "") if value is None else value
    if value.strip().lower() == "off":
        return None
    if value:
        return Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME", "")
    if base:
        return Path(base) / "nsres"
    try:
        return Path.home() / ".cache" / "nsres"
    except RuntimeError:  # no HOME and no passwd entry (an arbitrary container uid)
        return None


def noise_table(seed: int, size: int, cache: Path | None) -> NoiseTable:
    """The table of (seed, size), mapped from its file in ``cache`` (None: drawn in memory)."""
    if size < 1:
        raise ValueError(f"noise table size must be >= 1, got {size}")
    if cache is None:
        return NoiseTable(seed, size)
    try:
        values, shared = _shared(int(seed), int(size), cache)
    except OSError as err:
        log.warning("noise table: %s; drawing it in memory instead (the same values, not"
                    " shared with this machine's other processes)", _why(err))  # fmt: skip
        return NoiseTable(seed, size)
    if shared:
        log.info("noise table of seed %d: %s floats mapped from %s", seed, f"{size:,}",
                 _path(cache, seed, size))  # fmt: skip
    return NoiseTable(seed, size, values)


def _shared(seed: int, size: int, cache: Path) -> tuple[np.ndarray, bool]:
    """The table's values mapped from its file, written first if it is missing or wrong, and
    True; or drawn in memory (with a warning) if it cannot be written, and False."""
    path = _path(cache, seed, size)
    values = _mapped(path, seed, size)
    if values is None:
        cache.mkdir(parents=True, exist_ok=True)
        with _locked(cache / ".lock"):
            values = _mapped(path, seed, size, say=True)
            if values is None:
                try:
                    _write(path, seed, size)
                except OSError as err:
                    log.warning("noise table: cannot write %s: %s; drawing it in memory, not"
                                " shared", path, _why(err))  # fmt: skip
                    return noise_values(seed, size), False
                _evict(cache, path)
                values = _map(path, size)  # drawn just now: no second draw to check it
    if values is None:
        raise OSError(errno.EIO, f"{path} does not hold the table just written to it")
    with contextlib.suppress(OSError):
        os.utime(path)  # used last now (the folder keeps the KEEP_FILES used last)
    return values, True


def _path(cache: Path, seed: int, size: int) -> Path:
    """The file of the table (seed, size) in cache."""
    return cache / f"noise-{seed}-{size}.f32"


def _map(path: Path, size: int, say: bool = False) -> np.ndarray | None:
    """path's values mapped read-only, if it holds size float32; else None (and, with say, a
    warning when the file is there but of another size)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return None
    try:
        found = os.fstat(fd).st_size
        if found != 4 * size:
            if say:
                log.warning("noise table: %s has %d bytes, not %d; writing it again", path,
                            found, 4 * size)  # fmt: skip
            return None
        return np.frombuffer(mmap.mmap(fd, 4 * size, prot=mmap.PROT_READ), dtype=np.float32)
    finally:
        os.close(fd)


def _mapped(path: Path, seed: int, size: int, say: bool = False) -> np.ndarray | None:
    """path's values mapped read-only, if it is the table of (seed, size), every value
    compared with a fresh draw; else None (and, with say, a warning when it is wrong)."""
    values = _map(path, size, say)
    if values is None:
        return None
    start = 0
    for chunk in drawn(seed, size):
        stop = start + chunk.size
        if not np.array_equal(values[start:stop].view(np.uint32), chunk.view(np.uint32)):
            if say:
                log.warning("noise table: %s differs from seed %d's values in [%d, %d);"
                            " writing it again", path, seed, start, stop)  # fmt: skip
            return None
        start = stop
    return values


def drawn(seed: int, size: int) -> Iterator[np.ndarray]:
    """``noise_values(seed, size)`` in pieces of CHUNK values, in order: the generator's draws
    are sequential, so the pieces are the same bits (tests/common/test_noisefile.py)."""
    rng = np.random.default_rng(seed)
    for start in range(0, size, CHUNK):
        yield rng.standard_normal(min(CHUNK, size - start), dtype=np.float32)


def _write(path: Path, seed: int, size: int) -> None:
    """The table of (seed, size) into path, whole or not at all: drawn piece by piece into a
    temporary file, synced, then renamed."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        with open(tmp, "wb") as out:
            for chunk in drawn(seed, size):
                chunk.tofile(out)
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _evict(cache: Path, keep: Path) -> None:
    """Remove the least recently used tables beyond KEEP_FILES in all, or KEEP_BYTES besides
    keep (never keep itself), and the temporary files of writers killed mid-write."""
    for tmp in cache.glob(".noise-*.tmp"):
        with contextlib.suppress(OSError):
            if time.time() - tmp.stat().st_mtime > STALE_S:
                tmp.unlink()
    others = sorted((f for f in cache.glob("noise-*.f32") if f != keep), key=_used, reverse=True)
    held = 0
    for rank, old in enumerate(others, start=1):
        with contextlib.suppress(OSError):
            held += old.stat().st_size
            if rank >= KEEP_FILES or held > KEEP_BYTES:
                old.unlink()
                log.info("noise table: removed %s, the least recently used", old)


def _used(path: Path) -> float:
    """When path was last used (its mtime), or 0 if it is gone."""
    try:
        return path.stat().st_mtime
    except OSError:
        return 0.0


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """Hold an exclusive flock on path for the block (without one where the filesystem has
    no locks: the rename keeps a file whole either way, the table may only be drawn twice)."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError as err:
            if err.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.EINVAL):
                raise
        yield
    finally:
        os.close(fd)


def _why(err: OSError) -> str:
    """The OS's reason in err, with its file when it names one."""
    where = f" ({err.filename})" if err.filename else ""
    return f"{err.strerror or err}{where}"
