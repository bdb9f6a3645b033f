"""The project's benchmarks: each a script that prints its tables and writes its results as JSON."""

from __future__ import annotations

import json
from pathlib import Path


def write_results(out: str | Path, result: dict) -> None:
    """The results as JSON at ``out`` (its folder made where missing)."""
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(json.dumps(result, indent=1))
    print(f"\nwrote {out}")
