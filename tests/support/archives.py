"""archive.bin files for the archive tests: RAM-sequence BCs, filled archives, damage, and
replicas served in this process."""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np

from common import bus, wire
from common.storage.archive import Archive


def ram_bcs(n: int, seed: int = 0) -> list[np.ndarray]:
    """n RAM-sequence BCs of different lengths."""
    rng = np.random.default_rng(seed)
    return [
        rng.integers(0, 256, (int(rng.integers(4, 12)), 128)).astype(np.uint8) for _ in range(n)
    ]


def same(a: list[np.ndarray], b: list[np.ndarray]) -> bool:
    """Whether two lists of BCs are equal, element by element."""
    return len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def filled(path: Path, n: int) -> tuple[list[np.ndarray], list[int]]:
    """An archive of n BCs at path: (the BCs, the byte offset where each record starts)."""
    bcs, starts = ram_bcs(n), []
    archive = Archive(path)
    for i, bc in enumerate(bcs):
        starts.append(archive._size)
        assert archive.add(i, bc)
    archive.close()
    return bcs, starts


def damage(path: Path, offset: int, new: bytes) -> bytes:
    """Overwrite bytes of archive.bin at offset; the damaged file's bytes."""
    blob = bytearray((path / "archive.bin").read_bytes())
    blob[offset : offset + len(new)] = new
    (path / "archive.bin").write_bytes(bytes(blob))
    return bytes(blob)


def flip(path: Path, offset: int) -> bytes:
    """Flip every bit of one byte of archive.bin."""
    byte = (path / "archive.bin").read_bytes()[offset]
    return damage(path, offset, bytes([byte ^ 0xFF]))


class LiveReplica:
    """An archive replica served in this process on a real router: an ArchiveService over
    an in-memory archive holding ``bcs``, its records, adds and info served on its own
    client session (novelty and its token once started); its master states ``master()``."""

    def __init__(
        self,
        endpoint: str,
        run: str,
        bcs: list[np.ndarray],
        master: Callable[[], wire.ArchiveHead | None],
    ) -> None:
        from services.archive.service import ArchiveService
        from tests.support.bus import client_session

        self.session = client_session(endpoint)
        self.bus = bus.ArchiveBus(self.session, run)
        archive = Archive()
        for index, bc in enumerate(bcs):
            archive.add(index, bc)
        self.service = ArchiveService(
            run, archive, readers=2, fetch=self.bus.fetch_records, master=master
        )
        self.service.set_form(None)
        self.bus.serve_records(self.service.on_records)
        self.bus.serve_add(self.service.on_add)
        self.bus.serve_info(self.service.on_info)

    def start(self, novelty: bool = True) -> int:
        """Check and catch up (ArchiveService.start), then serve novelty and declare the
        token; how many records it fetched."""
        fetched = self.service.start(threading.Event())
        if novelty:
            self.bus.serve_novelty(self.service.on_novelty, workers=2)
        self.bus.declare_alive()
        return fetched

    def close(self) -> None:
        """Leave as the archive service does: the session first, then the bus."""
        self.session.close()
        self.bus.close()
