"""How our bags are cut into chunks: the one chunk size, and the episode layout both bag writers follow (no ROS
import).

Every chunk holds CHUNK_BYTES of records at most (uncompressed), and ends with an episode's end: a file cut short (a
crash, a full disk) keeps every episode that ended before the cut. Messages the training reader skips
(aope_interfaces_py.topic_kinds: answers and /clock) are put into chunks of their own, which it then need not
decompress.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from aope_interfaces_py.topic_kinds import AOPE, TopicKind

__all__ = ["CHUNK_BYTES", "EPISODE_BODY", "EPISODE_END", "EPISODE_START", "ChunkedWriter", "EpisodeChunks",
           "EpisodePart", "EpisodeUid"]

CHUNK_BYTES = 4 << 20
"""Uncompressed bytes of records per chunk, at most: the bag writer's, the recorder's and the collector's default."""


EpisodeUid = tuple[int, int, int]
"""(run, episode, seed): the uid every episode message carries."""
EpisodePart = int
EPISODE_START: EpisodePart = 0
EPISODE_BODY: EpisodePart = 1
EPISODE_END: EpisodePart = 2


class ChunkedWriter(Protocol):
    """What EpisodeChunks needs of a writer (bag_writer.BagFileWriter)."""

    def end_chunk(self) -> None: ...


class EpisodeChunks:
    """Lays a writer's messages out by episode, so that a file cut anywhere (a crash, a full disk) loses only the
    episode in flight: the salvage reader keeps every chunk before the damage, and every episode whose end lies in
    one of them has all its messages there.

    Both bag writers (the recorder's bursts, the collector's batches) queue their writes here — closures that write
    blocks of one episode's messages (or of none) — and write() does them: first those of no episode, then
    episode by episode in uid order, each as its start (which carries its seed, orders and policies: what
    re-simulating it needs, ahead of all its other messages), a chunk of the messages the training reader skips
    (TopicKind.training: answers and /clock; read_episodes(skip_answers=True) then need not decompress it), its other
    messages and its end,
    after which the chunk ends (so the next episode begins a chunk of its own). A caller that writes several
    episodes at once (the collector's lockstep batch) may give them all one uid: they then share their chunks, and
    a cut loses them together."""

    def __init__(self, writer: ChunkedWriter) -> None:
        self.writer = writer
        self._shared: list[Callable[[], None]] = []
        self._episodes: dict[EpisodeUid, list[tuple[EpisodePart, bool, Callable[[], None]]]] = {}

    def add(self, uid: EpisodeUid | None, write: Callable[[], None], *, part: EpisodePart = EPISODE_BODY,
            kind: TopicKind = AOPE) -> None:
        """Queue a write of messages of episode `uid` (None: of no episode) on a topic of `kind`; part EPISODE_END
        is its end."""
        if uid is None:
            self._shared.append(write)
        else:
            self._episodes.setdefault(uid, []).append((part, not kind.training, write))

    def write(self) -> None:
        """Do the queued writes (see the class docstring)."""
        shared, episodes, self._shared, self._episodes = self._shared, self._episodes, [], {}
        for write in shared:
            write()
        for uid in sorted(episodes):
            writes = episodes[uid]
            for write in [write for part, skip, write in writes if part == EPISODE_START and not skip]:
                write()
            skippable = [write for _, skip, write in writes if skip]
            if skippable:
                self.writer.end_chunk()
                for write in skippable:
                    write()
                self.writer.end_chunk()
            for _, _, write in sorted((entry for entry in writes if not entry[1] and entry[0] != EPISODE_START),
                                      key=lambda entry: entry[0]):
                write()
            if any(part == EPISODE_END for part, _, _ in writes):
                self.writer.end_chunk()
