"""glibc's malloc told what to do with freed large blocks: hand them back at once (a node) or keep them (a trainer).

A node (hand_large_blocks_back):

The bag writer compresses each chunk (4 MiB of records) on a pool thread; zstd's one-shot compression allocates
its output at the bound of the input (~4 MiB) and shrinks it to the compressed size. glibc serves such a block by
an mmap of its own at first, but each free of one raises its mmap threshold to that block's size (up to 32 MiB),
so from then on these blocks come from the compression threads' own arenas, which keep what they have freed until
more than twice the threshold lies free at their top. The recording simulator's RSS alternated between two levels
~9 MB apart over a 10,000-episode soak, and its fitted growth was +8 MB (issue 22); with the threshold fixed a
1,000-episode soak held it at 88-93 MB without a dip, against 102-105 MB.

A trainer and its collection workers (keep_freed_blocks): each iteration reads a bag whose arrays of the same sizes
come again the next iteration (CDSC LM: ~145 MB in blocks over glibc's largest mmap threshold, 32 MiB, so each an
mmap of its own), and each worker writes one. Fresh pages are zeroed by the kernel when first touched (numpy asks
for huge pages: perf shows init_pages_in_batches under do_huge_pmd_anonymous_page); pages freed a moment ago, by any
process, come cheaper (reads just after 200 MB had been touched and freed showed no such cost, 16 of 16). On this
machine that cost 0.1-0.4 s of system time in about a quarter of the trainer's reads (bench_train's read_s, issue
18), while the user CPU of a read was the same in every one. With every block from the heap and freed memory kept,
an iteration reuses the pages the last one faulted in (0.00-0.03 s of system time per CDSC HM iteration after the
first few, the trainer's resident size flat at 1.06 GB). It must hold in every process of the loop: kept in the
trainer alone, the workers got the cold pages instead (bench_train, five pairs: read_s -38 %, collect_s +35 %,
iteration_s +11 %); kept in both, read_s -32 %, collect_s -15 %, iteration_s +0.3 %.
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable

__all__ = ["KEPT_FREE_BYTES", "LARGE_BLOCK_BYTES", "hand_large_blocks_back", "keep_freed_blocks"]

LARGE_BLOCK_BYTES = 1 << 20
"""Blocks of this size or more are each an mmap of their own, unmapped when freed: a chunk's compression output is
~4 MiB, while no hot path allocates blocks near this size often (a page fault per 4 KiB of such a block)."""

KEPT_FREE_BYTES = 1 << 30
"""A trainer's heap keeps up to this much free at its top before it trims (a CDSC HM trainer's resident size stayed
at 1.06 GB with it, iterations 12-40)."""

# mallopt's parameter numbers (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_MMAP_MAX = -4


def _mallopt() -> Callable[[int, int], int] | None:
    return getattr(ctypes.CDLL(None), "mallopt", None)


def hand_large_blocks_back() -> bool:
    """Fix glibc's mmap threshold at LARGE_BLOCK_BYTES (a fixed threshold is never raised again); False where the C
    library has no mallopt (not glibc), and nothing changed."""
    mallopt = _mallopt()
    return mallopt is not None and mallopt(_M_MMAP_THRESHOLD, LARGE_BLOCK_BYTES) == 1


def keep_freed_blocks() -> bool:
    """No block an mmap of its own (every one from the heap), and up to KEPT_FREE_BYTES free at the heap's top
    kept, for the rest of the process; False where the C library has no mallopt (not glibc), and nothing changed."""
    mallopt = _mallopt()
    return mallopt is not None and mallopt(_M_MMAP_MAX, 0) == 1 and mallopt(_M_TRIM_THRESHOLD, KEPT_FREE_BYTES) == 1
