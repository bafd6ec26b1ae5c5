"""The files a cockpit serves: the page's own (nac_ros/web/, exactly those names) and the bags in its
``bag_dir`` with their summaries and nac-inspect reports."""
from __future__ import annotations

import importlib.resources
from pathlib import Path

from aiohttp import web

from nac_ros.bags.summary import list_bags, summarize_bag
from nac_ros.experiments.inspect_files import report_of

STATIC_FILES = ("cockpit.js", "cockpit.css")


def static_dir() -> Path:
    """nac_ros/web/ (located by path: the page's folder is data, not code this layer imports)."""
    return Path(str(importlib.resources.files("nac_ros"))) / "web"


def file_handler(path: Path):
    async def handler(request: web.Request) -> web.FileResponse:
        # no-store: after an update the browser must not keep running an old cockpit.js
        return web.FileResponse(path, headers={"Cache-Control": "no-store"})
    return handler


class BagList:
    """The bags in ``bag_dir``, each summarised once per version of its files (nac_ros/bags/summary.py)."""

    def __init__(self, bag_dir: Path) -> None:
        self.bag_dir = bag_dir
        self._summaries: dict[tuple, dict] = {}

    def scan(self, recording: str | None) -> list[dict]:
        """Summaries of the bags in bag_dir (a worker thread: reading bags must not stall driving);
        cached by path, size and modification time."""
        out = []
        for path in list_bags(self.bag_dir):
            if str(path) == recording:
                continue
            try:
                files = [path] if path.is_file() else sorted(f for f in path.iterdir() if f.is_file())
                key = (str(path), tuple((f.name, f.stat().st_size, f.stat().st_mtime_ns) for f in files))
            except OSError:
                continue
            if key not in self._summaries:
                self._summaries[key] = summarize_bag(path).as_dict()
            entry = self._summaries[key]
            if report_of(path) is not None:  # nac-inspect wrote a report beside the bag: the page links it
                entry = {**entry, "report": f"/report/{path.name}"}
            out.append(entry)
        return out

    def report(self, name: str) -> Path | None:
        """The nac-inspect report of the bag ``name`` in bag_dir, or None (also for a name that is a path)."""
        if name in ("", ".", "..") or "/" in name or "\\" in name:
            return None
        return report_of(self.bag_dir / name)
