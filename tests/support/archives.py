"""archive.bin files for the archive tests: RAM-sequence BCs, filled archives, damage."""

from __future__ import annotations

from pathlib import Path

import numpy as np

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
