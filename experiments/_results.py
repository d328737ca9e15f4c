"""What every experiment script shares: where its outputs go, and how they are written."""

from __future__ import annotations

import json
from pathlib import Path

OUT = Path(__file__).resolve().parent.parent / "docs" / "results"


def write_results(name: str, results: dict, text: str) -> None:
    """Write ``docs/results/NAME.json`` (``results``) and ``NAME.md`` (``text``), and print
    the table."""
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"{name}.json").write_text(json.dumps(results, indent=1))
    (OUT / f"{name}.md").write_text(text)
    print(text)
