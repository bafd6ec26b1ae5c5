"""nac-bag: bag maintenance (like ``ros2 bag``'s, which the PyPI wheels lack).

  nac-bag reindex BAG [BAG ...] [--force]

``reindex`` repairs a rosbag2 folder whose recorder never closed it (SIGKILL, power loss, a disk that
filled while closing) or whose MCAP chunks were damaged (nac_ros/bags/repair.py): it keeps every
chunk that decompresses and checks (its CRC, its declared sizes), also those after a damaged one,
writes the repaired file and metadata.yaml aside, verifies them, and only then swaps them in,
keeping the originals as ``FILE.orig`` and ``metadata.yaml.orig`` (sqlite3 bags: a hot journal
rolled back in a copy, metadata.yaml from the database). It prints one line per bag: what it did,
the messages kept per topic, the chunks kept and each damaged region dropped (where, why). A bag that
needs nothing is left alone (``--force`` rewrites it anyway, keeping the originals). A bag that a
living process is still recording is refused (naming the process), and so is one whose disk lacks
the room for the copy; neither is changed. Exit status 0, or 2 if a bag could not be repaired (one
line naming it).
"""
from __future__ import annotations

import argparse

from nac_ros.bags.repair import ReindexError, reindex
from nac_ros.cli.common import fail

PROG = "nac-bag"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=PROG, description="rosbag2 maintenance: repair unclosed or damaged bags.")
    sub = parser.add_subparsers(dest="command", required=True)
    re = sub.add_parser(
        "reindex", help="repair bags whose recorder never closed them or whose chunks are damaged (like `ros2 bag "
        "reindex`)",
        description="Keep every MCAP chunk that decompresses and checks, write the repaired file and metadata.yaml "
        "aside, verify them, then swap them in; the originals stay as FILE.orig and metadata.yaml.orig. A bag still "
        "being recorded, or without room for the copy, is refused and left as it is.")
    re.add_argument("bags", nargs="+", metavar="BAG", help="rosbag2 folder(s)")
    re.add_argument("--force", action="store_true",
                    help="rewrite closed, intact bags too (the originals are kept)")
    args = parser.parse_args(argv)
    status = 0
    for bag in args.bags:
        try:
            print(reindex(bag, force=args.force).line(), flush=True)
        except ReindexError as exc:
            status = fail(PROG, str(exc))
    return status


if __name__ == "__main__":
    raise SystemExit(main())
