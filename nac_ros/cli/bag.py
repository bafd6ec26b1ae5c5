"""nac-bag: bag maintenance (like ``ros2 bag``'s, which the PyPI wheels lack).

  nac-bag reindex BAG [BAG ...] [--force]

``reindex`` repairs a rosbag2 folder whose recorder never closed it (SIGKILL, power loss, a disk that
filled while closing): it keeps every complete MCAP chunk whose CRC checks, cuts the file after the
last one, writes the MCAP summary and metadata.yaml (for sqlite3 bags: metadata.yaml from the
database), and prints one line per bag: what it did, the messages kept per topic and what it
dropped. A bag that needs nothing is left alone (``--force`` rewrites summary and metadata anyway).
Exit status 0, or 2 if a bag could not be repaired (one line naming it).
"""
from __future__ import annotations

import argparse

from nac_ros.bags.repair import ReindexError, reindex
from nac_ros.cli.common import fail

PROG = "nac-bag"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=PROG, description="rosbag2 maintenance: repair unclosed bags.")
    sub = parser.add_subparsers(dest="command", required=True)
    re = sub.add_parser("reindex", help="repair bags whose recorder never closed them (like `ros2 bag reindex`)")
    re.add_argument("bags", nargs="+", metavar="BAG", help="rosbag2 folder(s)")
    re.add_argument("--force", action="store_true", help="rewrite the summary and metadata.yaml of closed bags too")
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
