"""Where nac-inspect's report of a bag lies: a folder beside the bag (``bags/NAME.inspect/``), so the
cockpit can link the report of a recording without importing the scorer (torch); and the inspector's
defaults, so nac-inspect checks its arguments before torch loads."""
from __future__ import annotations

from pathlib import Path

REPORT_SUFFIX = ".inspect"  # bags/NAME -> bags/NAME.inspect/report.html (not a bag: list_bags skips it)
REPORT_HTML = "report.html"
REPORT_JSON = "report.json"
FLAG_BELOW = -3.0  # A(s, a) under which a demonstrated step is flagged (return units)
WORST_N = 8  # worst moments shown


def report_dir_for(bag: str | Path) -> Path:
    """Where nac-inspect writes the report of ``bag`` unless told otherwise."""
    bag = Path(bag)
    return bag.parent / f"{bag.name}{REPORT_SUFFIX}"


def report_of(bag: str | Path) -> Path | None:
    """The HTML report of ``bag`` if nac-inspect wrote one beside it."""
    path = report_dir_for(bag) / REPORT_HTML
    return path if path.is_file() else None
