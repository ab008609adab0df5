"""A node's large freed blocks go back to the system (aope_interfaces_py.allocator, issue 22): two threads compress
4 MiB chunks as the bag writer's pool does, in a process started as every node starts (init_ros), and in one that
is not. A trainer's stay in the process for the next iteration (issue 18: the bag read's fresh pages)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from ros_support import ROOT, ros_environment

_PROBE = """
import sys, threading
import numpy as np, rclpy, zstandard
from aope_interfaces_py.params import init_ros

def rss_mb():
    return next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmRSS")) / 1024

if sys.argv[1] == "node":
    assert init_ros("allocator_probe", []) is not None
chunk = np.random.default_rng(0).integers(0, 16, 4 << 20, dtype=np.uint8)
both = threading.Barrier(2)

def compress_chunks():
    for _ in range(30):
        compressed = zstandard.ZstdCompressor(level=1).compress(chunk)
        both.wait()  # both threads hold a chunk's output at once, as the writer's pool does
        del compressed

before = rss_mb()
threads = [threading.Thread(target=compress_chunks) for _ in range(2)]
for thread in threads:
    thread.start()
for thread in threads:
    thread.join()
print(rss_mb() - before)
if rclpy.ok():
    rclpy.shutdown()
"""


_TRAINER_PROBE = """
import sys
import numpy as np
from aope_interfaces_py.allocator import keep_freed_blocks

def rss_mb():
    return next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmRSS")) / 1024

if sys.argv[1] == "trainer":
    assert keep_freed_blocks()
before = rss_mb()
block = np.ones(64 << 17)  # 64 MiB, over glibc's largest mmap threshold (32 MiB): an mmap of its own by default
del block
print(rss_mb() - before)
"""


def _kept_mb(tmp_path: Path, start: str, probe: str = _PROBE) -> float:
    with ros_environment(tmp_path) as env:
        done = subprocess.run([sys.executable, "-c", probe, start], env=env, capture_output=True, text=True,
                              timeout=120, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    return float(done.stdout.split()[-1])


def test_a_node_hands_its_freed_chunk_buffers_back(tmp_path: Path) -> None:
    assert _kept_mb(tmp_path, "node") < 1.5


def test_without_it_the_compression_threads_keep_them(tmp_path: Path) -> None:
    """What the probe above would see in a node that did not fix the threshold (glibc's default)."""
    assert _kept_mb(tmp_path, "plain") > 3.0


def test_a_trainer_keeps_its_freed_large_blocks_for_the_next_iteration(tmp_path: Path) -> None:
    assert _kept_mb(tmp_path, "trainer", _TRAINER_PROBE) > 60


def test_by_default_a_freed_large_block_goes_back_at_once(tmp_path: Path) -> None:
    assert _kept_mb(tmp_path, "plain", _TRAINER_PROBE) < 4
