# output.py - how every benchmark hands its figures over: printed, and written as JSON
"""One place for the benchmarks' output format."""
from __future__ import annotations

import json
from pathlib import Path

__all__ = ["publish"]


def publish(figures: dict, out: Path) -> None:
    """Print `figures` one per line and write them to `out` (JSON)."""
    for key, value in figures.items():
        if isinstance(value, float):
            print(f"{key:36s} {value:10.2f}")
        elif isinstance(value, dict) and all(isinstance(v, float) for v in value.values()):
            print(key)   # a breakdown (stage -> time): one line each
            for name, v in value.items():
                print(f"  {name:34s} {v:10.2f}")
        elif not isinstance(value, dict):
            print(f"{key:36s} {value}")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(figures, indent=2) + "\n")
    print(f"wrote {out}")
