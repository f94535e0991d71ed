"""The torchrun entry point of training, and ``parallelnet train`` without the CLI
(``launch.commands.train``)::

    torchrun --nproc_per_node 4 launch/train.py --config paper --dataroot /data/nuscenes --out runs/paper
    python launch/train.py --config quick --out runs/quick
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: `python launch/train.py` / `torchrun launch/train.py`
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from launch.commands.train import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
