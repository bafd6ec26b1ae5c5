"""What a bag may declare before anything is allocated for it: MCAP chunk sizes, message counts, and
decompression that never produces more than a chunk declares.

An MCAP chunk index (the summary) declares each chunk's compressed and uncompressed size; readers
allocate and decompress by those numbers. A 64 KB zstd chunk can expand to 2 GiB (zstd's format
allows ~32768:1), so a bag is checked against these bounds first (the bag reader, ``nac-bag
reindex``) and decompression stops at the declared size (:func:`decompress_chunk`).

Measured: the bundled ``bags/demo_mixed`` has 27 zstd chunks of at most 1.0 MiB at ratios 14.5-17.7;
our writers (crashsafe.py, rosbags) close a chunk at 1 MiB and ``ros2 bag record``'s MCAP plugin at
768 KiB, each plus at most one message. All-black frames compress far better (84x84 mono8: ~400:1,
640x480 rgb8: ~14600:1, a 24 MB 4K frame: ~31000:1), so the ratio bound is zstd's own limit: a
chunk claiming more cannot be zstd, and only the absolute size tells a bomb from a dark camera.
"""
from __future__ import annotations

import lz4.frame

try:  # rosbags' own choice of zstd binding
    from compression import zstd  # type: ignore[import-not-found]  # Python >= 3.14
except ImportError:  # pragma: no cover
    from backports import zstd

# Largest declared uncompressed chunk accepted: a writer's chunk target (1 MiB) plus the largest
# message the reader decodes (images.MAX_COMPRESSED_BYTES, 64 MiB; a 4K bgra8 Image is 33 MB), twice over.
MAX_CHUNK_BYTES = 128 * 1024 * 1024
# Largest message accepted from a bag compressed per message (rosbag2 compression_mode: message): the
# largest the reader decodes (images.MAX_COMPRESSED_BYTES; a 4K bgra8 Image is 33 MB).
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
# Largest uncompressed/compressed ratio accepted: zstd's format maximum (a 128 KiB block costs at
# least 4 bytes: a 3-byte header and one RLE byte); lz4 and an uncompressed chunk stay far below it.
MAX_CHUNK_RATIO = 32768
# Largest declared uncompressed bytes of chunks whose time ranges overlap: rosbags' reader holds
# every chunk it has opened until its last message is read, so overlapping chunks are held together.
MAX_OPEN_CHUNK_BYTES = 2 * MAX_CHUNK_BYTES
# Fewest bytes of storage file a message takes, to bound the message counts a bag's metadata declares:
# an indexed MCAP chunk holds a 16-byte index entry per message (rosbags, ros2 bag record and our writer
# index every chunk), an unchunked MCAP message record is at least 31 bytes, a sqlite3 row more.
MIN_MESSAGE_BYTES = 16
# Each compression's own ceiling on the ratio ("" stores the bytes as they are).
COMPRESSION_RATIO = {"": 1, "lz4": 256, "zstd": MAX_CHUNK_RATIO}


class ChunkError(ValueError):
    """A chunk that declares what no legitimate writer produces, or decompresses to other than it declares."""


def chunk_problem(compression: str, uncompressed: int, compressed: int) -> str | None:
    """Why a chunk's declared sizes are refused (a phrase for an error line), or None if they are plausible."""
    if compression not in COMPRESSION_RATIO:
        return f"unsupported compression {compression!r}"
    if uncompressed < 0 or compressed < 0:
        return f"negative size (uncompressed {uncompressed}, compressed {compressed} bytes)"
    if uncompressed > MAX_CHUNK_BYTES:
        return (f"declares {uncompressed} bytes uncompressed from {compressed} compressed, more than the "
                f"{MAX_CHUNK_BYTES} bytes a chunk may hold")
    if uncompressed > max(compressed, 1) * COMPRESSION_RATIO[compression]:
        return (f"declares {uncompressed} bytes uncompressed from {compressed} compressed, more than "
                f"{compression or 'an uncompressed chunk'} can expand ({COMPRESSION_RATIO[compression]}:1)")
    return None


def decompress_chunk(data: bytes, compression: str, size: int) -> bytes:
    """A chunk's ``data`` decompressed, never to more than the declared ``size`` bytes (nor more than
    :data:`MAX_CHUNK_BYTES`): :class:`ChunkError` if the sizes are implausible or the output differs."""
    problem = chunk_problem(compression, size, len(data))
    if problem:
        raise ChunkError(f"chunk {problem}")
    raw = decompress_bounded(data, compression, size, "chunk")
    if len(raw) > size:
        raise ChunkError(f"chunk decompresses to more than the {size} bytes it declares")
    if len(raw) < size:
        raise ChunkError(f"chunk decompresses to {len(raw)} bytes, it declares {size}")
    return raw


def decompress_bounded(data: bytes, compression: str, limit: int, what: str = "data") -> bytes:
    """``data`` decompressed to at most ``limit + 1`` bytes (one more than ``limit`` tells the caller the
    data holds more): concatenated frames, each decompressed only as far as the bound allows. Errors
    (:class:`ChunkError`) start with ``what``."""
    if compression == "":
        return bytes(data[:limit + 1])
    if compression not in COMPRESSION_RATIO:
        raise ChunkError(f"unsupported compression {compression!r}")
    make = zstd.ZstdDecompressor if compression == "zstd" else lz4.frame.LZ4FrameDecompressor
    parts, total, rest = [], 0, memoryview(data)
    while rest.nbytes and total <= limit:
        d = make()
        try:
            out = d.decompress(rest, max_length=limit + 1 - total)
        except Exception as exc:  # zstd.ZstdError, RuntimeError (lz4): corrupt compressed data
            raise ChunkError(f"{what} does not decompress: {exc}") from exc
        if out:  # (a skippable frame gives nothing)
            parts.append(out)
        total += len(out)
        if not d.eof:  # stopped at the bound, or the data ends inside a frame
            if total <= limit:
                raise ChunkError(f"{what} ends inside a compressed frame after {total} bytes")
            break
        rest = memoryview(d.unused_data or b"")
    return parts[0] if len(parts) == 1 else b"".join(parts)  # one frame (the usual case): not copied
