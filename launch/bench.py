"""The benchmarks as a script, ``parallelnet bench`` without the CLI (``launch.commands.bench``)::

    python launch/bench.py train --quick
    python launch/bench.py infer --preset paper --device cuda
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):  # `python launch/bench.py ...` from a checkout
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from launch.commands.bench import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
