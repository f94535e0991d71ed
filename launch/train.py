"""Train ParallelNet or a baseline (single process, --nproc N, or under torchrun).

Examples::

    parallelnet train --config quick --dataroot worlds/small --out runs/quick
    parallelnet train --config paper --version v1.0-trainval --dataroot /data/nuscenes --out runs/paper
    parallelnet train --config quick --set model.arch=mtp \
        --set 'model.branch_layers=["drivable+lane+ped_crossing+walkway+agents"]' --out runs/mtp
    parallelnet train --out runs/quick --resume --epochs 12      # continue a run (exactly)
    python launch/train.py --config quick ...                    # the same, without the CLI
    torchrun --nproc-per-node 4 launch/train.py --config paper ...   # branch-parallel (runner)

``--config`` is a preset name (quick, paper) or a TOML file; ``--set section.key=value`` overrides any
field (repeatable). With ``--version v1.0-mini`` the splits default to mini_train / mini_val, otherwise
train / val. ``--nproc N`` > 1 spawns N local ranks of the branch-parallel runner, and under torchrun
(``WORLD_SIZE`` > 1) this process is one rank: ``launch.trainer.train`` in every case, the same loop.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

# seconds a rank that does not print a command-line error waits before it exits (see ``run``)
QUIET_COPY_WAIT_S = 30.0

if __package__ in (None, ""):  # run as a script: `python launch/train.py` / `torchrun launch/train.py`
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", default="quick", help="preset name (quick, paper) or path to a TOML config file"
    )
    parser.add_argument(
        "--dataroot",
        default=None,
        help="nuScenes dataroot (real nuScenes or an embedded world); default: the config's data.dataroot",
    )
    parser.add_argument(
        "--version",
        default=None,
        help="dataset version, e.g. v1.0-mini, v1.0-trainval; default: the config's data.version",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="run folder to write (default: runs/<config>-<timestamp>)"
    )
    parser.add_argument("--epochs", type=int, default=None, help="override train.epochs")
    parser.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="stop after this many optimizer steps (override train.max_steps; 0 = no limit)",
    )
    parser.add_argument("--seed", type=int, default=None, help="override train.seed")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config field, e.g. --set model.num_modes=6 (repeatable)",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out from its last.pt (its config.toml, plus overrides)",
    )
    parser.add_argument(
        "--nproc", type=int, default=1, help="processes for branch-parallel training (1 = this process)"
    )
    parser.add_argument("--print-config", action="store_true", help="print the resolved config and exit")


def resolve_config(args: argparse.Namespace):  # -> RunConfig
    """The run config from the flags (``--config`` or, with --resume, the run folder's config.toml)."""
    from launch.config import ConfigError, load_config

    overrides = list(args.overrides)
    if args.dataroot is not None:
        overrides.append(f"data.dataroot={_quote(str(args.dataroot))}")
    if args.version is not None:
        overrides.append(f"data.version={_quote(args.version)}")
    if args.epochs is not None:
        overrides.append(f"train.epochs={args.epochs}")
    if args.max_steps is not None:
        overrides.append(f"train.max_steps={args.max_steps}")
    if args.seed is not None:
        overrides.append(f"train.seed={args.seed}")
    source = args.config
    if args.resume:
        if args.out is None:
            raise ConfigError("--resume needs --out RUN_FOLDER (the run to continue)")
        source = str(Path(args.out) / "config.toml")
        if not Path(source).is_file():
            raise ConfigError(f"cannot resume: {source} does not exist; start the run without --resume")
    return load_config(source, overrides)


def _quote(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def run(args: argparse.Namespace) -> int:
    """Entry of ``parallelnet train``: 0 when the run trained, 2 with a one-line error (on stderr) when it
    cannot start or continue, 130 when interrupted."""
    import os

    from rich.console import Console
    from rich.markup import escape

    from launch.config import ConfigError, to_toml
    from launch.trainer import TrainError, train
    from parallel_backbones.distributed import DistributedRunError
    from parallel_backbones.placement import PlacementError

    console = Console(stderr=True, soft_wrap=True)  # an error is one unbroken line
    # under torchrun every rank runs this; what the command line decides (config, layout) fails the same
    # on every rank of a node and is printed by its first rank only. The other ranks must not exit first:
    # torchrun stops the whole group at the first exit, and a first rank stopped before it printed would
    # leave the user with no message at all. So they wait (torchrun stops them once the first rank has
    # exited; under a launcher that does not, they exit after the wait).
    quiet_copy = int(os.environ.get("WORLD_SIZE", "1")) > 1 and int(os.environ.get("LOCAL_RANK", "0")) > 0

    def fail(label: str, err: BaseException, same_on_every_rank: bool = False) -> int:
        if not (quiet_copy and same_on_every_rank):
            console.print(f"[red]{label}:[/red] {escape(' '.join(str(err).split()))}", highlight=False)
        else:
            time.sleep(QUIET_COPY_WAIT_S)
        return 2

    try:
        cfg = resolve_config(args)
    except ConfigError as e:
        return fail("config error", e, same_on_every_rank=True)
    if args.print_config:
        print(to_toml(cfg))
        return 0
    out = args.out or Path("runs") / f"{Path(args.config).stem}-{time.strftime('%Y%m%d-%H%M%S')}"
    try:
        result = train(cfg, out, resume=args.resume, nproc=args.nproc, console=console)
    except (ConfigError, PlacementError) as e:
        return fail("error", e, same_on_every_rank=True)
    except DistributedRunError as e:
        if isinstance(e.cause, (TrainError, ValueError, LookupError, FileNotFoundError)):
            return fail("error", e.cause)  # an error with its fix: the line one process prints
        fail("error", e)
        console.print(f"[dim]the rank's traceback:\n{escape(e.details)}[/dim]", highlight=False)
        return 2
    except (TrainError, FileNotFoundError, ValueError) as e:
        return fail("error", e)
    except KeyboardInterrupt:
        console.print(f"interrupted; continue with `parallelnet train --out {out} --resume` (from its last "
                      "last.pt), or start again without --resume if it has none", highlight=False)
        return 130
    if result is not None:
        v = result.last_val
        console.print(
            f"run folder [bold]{result.run_dir}[/bold]: {result.step} steps, "
            f"{result.epoch} epochs; "
            f"val minADE_5 {v.get('minADE_5', float('nan')):.3f} minADE_10 "
            f"{v.get('minADE_10', float('nan')):.3f} "
            f"MissRate_5 {v.get('MissRate_5', float('nan')):.3f}; "
            f"best {cfg.train.best_metric} {result.best_value:.4f}"
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="launch/train.py",
        description=__doc__.strip().splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
