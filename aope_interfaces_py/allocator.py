"""glibc's malloc told to hand large blocks back to the system at once: what keeps a recording node's RSS flat.

The bag writer compresses each chunk (4 MiB of records) on a pool thread; zstd's one-shot compression allocates
its output at the bound of the input (~4 MiB) and shrinks it to the compressed size. glibc serves such a block by
an mmap of its own at first, but each free of one raises its mmap threshold to that block's size (up to 32 MiB),
so from then on these blocks come from the compression threads' own arenas, which keep what they have freed until
more than twice the threshold lies free at their top. The recording simulator's RSS alternated between two levels
~9 MB apart over a 10,000-episode soak, and its fitted growth was +8 MB (issue 22); with the threshold fixed a
1,000-episode soak held it at 88-93 MB without a dip, against 102-105 MB.
"""

from __future__ import annotations

import ctypes

__all__ = ["LARGE_BLOCK_BYTES", "hand_large_blocks_back"]

LARGE_BLOCK_BYTES = 1 << 20
"""Blocks of this size or more are each an mmap of their own, unmapped when freed: a chunk's compression output is
~4 MiB, while no hot path allocates blocks near this size often (a page fault per 4 KiB of such a block)."""

_M_MMAP_THRESHOLD = -3
"""mallopt's parameter number (malloc.h)"""


def hand_large_blocks_back() -> bool:
    """Fix glibc's mmap threshold at LARGE_BLOCK_BYTES (a fixed threshold is never raised again); False where the C
    library has no mallopt (not glibc), and nothing changed."""
    mallopt = getattr(ctypes.CDLL(None), "mallopt", None)
    return mallopt is not None and mallopt(_M_MMAP_THRESHOLD, LARGE_BLOCK_BYTES) == 1
