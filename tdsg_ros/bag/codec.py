"""Chunk decompression for the MCAP reader, bounded by the chunk header's declared size.

A chunk header declares its uncompressed size, and zstd sizes its output buffer from it (or from
the frame's own content size); lz4 had no bound at all. A crafted header (2^40 bytes) or a small
frame that inflates to gigabytes (a decompression bomb) could take the machine's memory before
any check ran. So a declared size above `MAX_CHUNK_BYTES` is refused before decompressing, a zstd
frame that says it holds more than the header declares is refused from its header, and lz4 stops
one byte past the declared size. Each refusal is a `Corrupt` chunk (skipped and listed in a
non-strict read, an error in a strict one), its reason naming the sizes.
"""

from __future__ import annotations

from tdsg_ros.bag.source import BagError

# rosbag2 writes ~768 KiB chunks and rosbags 1 MiB; mcap's writers default to a few MiB. A chunk
# held whole in memory beyond this is no recorder's doing.
MAX_CHUNK_BYTES = 1 << 30


class Corrupt(Exception):
    """A chunk whose content is damaged (skippable), as opposed to a file that is not MCAP."""

    def __init__(self, reason: str, undeclared: bool = False) -> None:
        super().__init__(reason)
        self.undeclared = undeclared


def _mib(n: int) -> str:
    return f"{n / 2**20:.0f} MiB"


def decompress(kind: str, data: bytes, size: int, where: str, limit: int = MAX_CHUNK_BYTES) -> bytes:
    """The chunk's records: `data` decompressed with codec `kind` ('' = stored), at most `size` bytes.

    BagError for an unknown codec (not MCAP as we read it); Corrupt for a size over `limit`, data
    that does not decompress, or data that decompresses to more than `size`."""
    if kind not in ("", "zstd", "lz4"):
        raise BagError(f"{where}: unknown chunk compression {kind!r}")
    if size > limit:
        raise Corrupt(
            f"the chunk header declares {size} bytes uncompressed, more than the {_mib(limit)} a chunk "
            "may hold (a damaged or crafted header); not decompressed"
        )
    try:
        if kind == "zstd":
            import zstandard

            declared = zstandard.frame_content_size(data)
            if declared > size:  # -1: the frame does not say; decompress() then stops at `size`
                raise Corrupt(f"the zstd frame declares {declared} bytes, the chunk header {size}")
            return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        if kind == "lz4":
            import lz4.frame

            dec = lz4.frame.LZ4FrameDecompressor()
            out = dec.decompress(data, max_length=size + 1)
            if len(out) > size:
                raise Corrupt(f"chunk decompresses to more than the {size} bytes its header declares")
            return out
    except Corrupt:
        raise
    except Exception as exc:  # noqa: BLE001 - every codec failure means the same thing here
        raise Corrupt(f"chunk does not decompress ({kind}: {exc})") from None
    return data
