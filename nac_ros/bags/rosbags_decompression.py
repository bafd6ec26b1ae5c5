"""rosbags' decompression, bounded: what an MCAP chunk or a per-message compressed bag expands to.

rosbags decompresses a chunk with no bound on its output and checks the size afterwards (a 64 KB zstd
chunk fills 2 GiB first). Importing this module (nac_ros/bags/bagfile.py does, before any bag is
opened) replaces its decompressors by limits.py's, which stop at the size the chunk declares, so a
chunk that expands past it is refused having produced one byte more; a message of a bag compressed
per message decompresses to at most limits.MAX_MESSAGE_BYTES. Their failures are
``limits.ChunkError``s, which the reader turns into a :class:`~nac_ros.bags.bagfile.BagError`.
"""
from __future__ import annotations

import rosbags.rosbag2.reader as _rosbag2_reader
import rosbags.rosbag2.storage_mcap as _storage_mcap

from nac_ros.bags import limits


class _BoundedZstd:
    """rosbags' zstd module as its per-message decompression (rosbag2 ``compression_mode: message``)
    sees it: a message decompresses to at most limits.MAX_MESSAGE_BYTES."""

    def __init__(self, module) -> None:
        self._module = module

    def __getattr__(self, name: str):
        return getattr(self._module, name)

    def decompress(self, data: bytes) -> bytes:
        raw = limits.decompress_bounded(data, "zstd", limits.MAX_MESSAGE_BYTES, "compressed message")
        if len(raw) > limits.MAX_MESSAGE_BYTES:
            raise limits.ChunkError(f"compressed message of {len(data)} bytes expands to more than "
                                    f"{limits.MAX_MESSAGE_BYTES} bytes")
        return raw


def bound_rosbags_decompression() -> None:
    """rosbags decompresses an MCAP chunk (and a message of a bag compressed per message) with no bound
    on its output and checks the size afterwards: a 64 KB zstd chunk fills 2 GiB first. Its
    decompressors become limits.py's, which stop at the size the chunk declares (rosbags is pinned:
    if its hooks move, importing the reader fails here rather than reading unbounded)."""
    table = getattr(_storage_mcap, "DECOMPRESSORS", None)
    if not isinstance(table, dict) or set(table) != {"", "lz4", "zstd"} or not hasattr(_rosbag2_reader, "zstd"):
        raise ImportError("rosbags' decompressors are not where nac_ros/bags/rosbags_decompression.py bounds them")
    for compression in ("", "lz4", "zstd"):
        table[compression] = lambda data, size, c=compression: limits.decompress_chunk(data, c, size)
    if not isinstance(_rosbag2_reader.zstd, _BoundedZstd):
        _rosbag2_reader.zstd = _BoundedZstd(_rosbag2_reader.zstd)


bound_rosbags_decompression()
