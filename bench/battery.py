"""The scenario battery from the repository root, without installing the console script.

Not a test. Same options as ``flightstack battery`` (docs/robustness.md)::

    python bench/battery.py --count 200 --seed 1 --out runs/battery
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightstack.cli import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main(["battery", *sys.argv[1:]]))
