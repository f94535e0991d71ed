"""A rank of the torchrun restart test (``tests/test_runner.py``); run by torchrun, not by pytest.

``python -m torch.distributed.run ... tests/torchrun_worker.py OUT MARKER``: trains the tests' tiny
config on synthetic scenes; rank 1 kills itself (SIGKILL) in epoch 2 unless MARKER exists, so the
first attempt fails and torchrun's restart has to resume from ``OUT/last.pt``.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from parallel_backbones.runner import train_distributed  # noqa: E402
from tests.test_runner import SyntheticScenes, tiny_config  # noqa: E402


def main() -> None:
    out, marker = sys.argv[1], sys.argv[2]
    data = SyntheticScenes(24, 4, kill=(1, 5, marker))
    train_distributed(tiny_config(), out, None, data, SyntheticScenes(8, 4, seed=1))


if __name__ == "__main__":
    main()
