"""The worker's own process: its id on the bus, one core, a tamed malloc, its memory."""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import json
import os
import socket
import uuid

import cv2
import numpy as np
import torch
import zenoh

from common import wire


def worker_id(chosen: str, conf: zenoh.Config) -> str:
    """The id chosen (``--id``), else the session's login, else host-pid-xxxx."""
    return chosen or login_id(conf) or default_worker_id()


def default_worker_id() -> str:
    """host-pid-xxxx: unique and readable in the spy and in status."""
    return f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:4]}"


def login_id(conf: zenoh.Config) -> str:
    """The user name the session logs in with, if it is a valid id (else empty).

    On a secured bus each worker has its own login and the ACL lets it use only its own
    result, claim and liveliness keys, so its id must be that login.
    """
    try:
        user = json.loads(conf.get_json("transport/auth/usrpwd/user"))
    except (zenoh.ZError, ValueError):
        return ""
    try:
        return wire.check_id(user) if user else ""
    except wire.WireError:
        return ""


def one_core() -> None:
    """Set the process up to play episodes on one core, its memory handed back as it goes."""
    tame_malloc()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)  # one core per worker: a resize split over threads only contends
    np.seterr(all="ignore")


def tame_malloc() -> None:
    """Fixed glibc malloc thresholds: freed episode buffers go back to the system.

    With the default dynamic mmap threshold, the large per-episode buffers (VBN pass, fc
    weights) end up on the heap once one is freed, and the heap only grows: about 25 MB of
    resident memory per worker that no one uses. Two arenas are enough for one worker.
    """
    name = ctypes.util.find_library("c")
    if not name:
        return
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(name)
        for option, value in ((-3, 256 * 1024), (-1, 1024 * 1024), (-8, 2)):
            libc.mallopt(option, value)  # M_MMAP_THRESHOLD, M_TRIM_THRESHOLD, M_ARENA_MAX


def available_mb() -> float | None:
    """The memory this machine has free for new work, in MB (MemAvailable), or None."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def rss_mb() -> float:
    """This process's resident memory in MB (0 where /proc is missing)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
    except (OSError, ValueError, IndexError):
        return 0.0
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
