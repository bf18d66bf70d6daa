"""What the accuracy study measured for each preset (error band, time per frame), for the run report
and the add-on's panel. `python -m tools.study` writes core/data/preset_expectations.json; the core
only reads it."""
from __future__ import annotations

import json
from pathlib import Path

EXPECTATIONS = Path(__file__).resolve().parent / "data" / "preset_expectations.json"


def expected_for_preset(name: str, path: Path = EXPECTATIONS) -> dict | None:
    """What the study measured for preset `name` (error band, ms per frame), or None if unknown."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    entry = data.get("presets", {}).get(name)
    if entry is None:
        return None
    return {**entry, "study": data.get("study")}
