"""Train ParallelNet or a baseline (single process, --nproc N, or under torchrun).

Examples::

    parallelnet train --config quick --dataroot worlds/small --out runs/quick
    parallelnet train --config paper --version v1.0-trainval --dataroot /data/nuscenes --out runs/paper
    parallelnet train --config quick --set model.arch=mtp \
        --set 'model.branch_layers=["drivable+lane+ped_crossing+walkway+agents"]' --out runs/mtp
    parallelnet train --out runs/quick --resume --epochs 12      # continue a run (exactly)
    python launch/train.py --config quick ...                    # the same, without the CLI
    torchrun --nproc-per-node 4 launch/train.py --config paper ...   # branch-parallel (runner)

``--config`` is a preset name (quick, paper, study, tiny) or a TOML file; ``--set section.key=value``
overrides any field (repeatable). With ``--version v1.0-mini`` the splits default to mini_train / mini_val,
otherwise train / val. ``--nproc N`` > 1 spawns N local ranks of the branch-parallel runner, and under
torchrun (``WORLD_SIZE`` > 1) this process is one rank: ``launch.training.trainer.train`` in every case.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any

from launch.commands.options import add_set_option
from launch.console import fail, stderr

# seconds a rank that does not print a command-line error waits before it exits (see ``run``)
QUIET_COPY_WAIT_S = 30.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", default="quick",
        help="preset name (quick, paper, study, tiny) or path to a TOML config file",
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
        "--out", type=Path, default=None,
        help="run folder to write (default: runs/<config>-<timestamp>, one for every rank and restart)",
    )
    parser.add_argument("--epochs", type=int, default=None, help="override train.epochs")
    parser.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="stop after this many optimizer steps (override train.max_steps; 0 = no limit)",
    )
    parser.add_argument("--seed", type=int, default=None, help="override train.seed")
    add_set_option(parser, "override a config field, e.g. --set model.num_modes=6 (repeatable)")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out from its last.pt (its config.toml, plus overrides)",
    )
    parser.add_argument(
        "--nproc", type=int, default=1, help="processes for branch-parallel training (1 = this process)"
    )
    parser.add_argument("--print-config", action="store_true", help="print the resolved config and exit")


def resolve_config(args: argparse.Namespace) -> Any:  # -> launch.config.RunConfig
    """The run config from the flags (``--config`` or, with --resume, the run folder's config.toml);
    ``ConfigError`` for a config that cannot be used."""
    from launch import runs
    from launch.config import ConfigError, load_config, toml_value

    overrides = list(args.overrides)
    if args.dataroot is not None:
        overrides.append(f"data.dataroot={toml_value(str(args.dataroot))}")
    if args.version is not None:
        overrides.append(f"data.version={toml_value(args.version)}")
    for key, value in (("epochs", args.epochs), ("max_steps", args.max_steps), ("seed", args.seed)):
        if value is not None:
            overrides.append(f"train.{key}={value}")
    source = args.config
    if args.resume:
        if args.out is None:
            raise ConfigError("--resume needs --out RUN_FOLDER (the run to continue)")
        source = str(runs.config_file(args.out))
        if not Path(source).is_file():
            raise ConfigError(f"cannot resume: {source} does not exist; start the run without --resume")
    return load_config(source, overrides)


def _quiet_copy() -> bool:
    """Under torchrun every rank runs this command; what the command line decides (config, layout) fails
    the same on every rank of a node and is printed by its first rank only. The other ranks must not exit
    first (torchrun stops the whole group at the first exit, before the first rank printed), so they wait
    (torchrun stops them once the first rank has exited; under a launcher that does not, they exit after
    ``QUIET_COPY_WAIT_S``)."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1 and int(os.environ.get("LOCAL_RANK", "0")) > 0


def _fail(label: str, err: BaseException, same_on_every_rank: bool = False) -> int:
    if _quiet_copy() and same_on_every_rank:
        time.sleep(QUIET_COPY_WAIT_S)
        return 2
    return fail(label, err)


def _train(cfg: Any, args: argparse.Namespace, out: Path) -> int:
    """``train`` with the command's one-line errors: 0, 2 (an error with its fix), ``PREEMPTED_EXIT`` (75:
    stopped by a signal, resumable) or 130 (interrupted)."""
    from rich.markup import escape

    from data.atomic import WriteFailed
    from launch.config import ConfigError
    from launch.runs import RunFolderError
    from launch.training import Preempted, TrainError
    from launch.training.trainer import train
    from parallel_backbones.distributed import DistributedRunError
    from parallel_backbones.placement import PlacementError

    known = (TrainError, RunFolderError, WriteFailed, ValueError, LookupError, FileNotFoundError)
    try:
        result = train(cfg, out, resume=args.resume, nproc=args.nproc, console=stderr)
    except PlacementError as e:  # its list of the layouts that fit, as a list
        if _quiet_copy():
            return _fail("error", e, same_on_every_rank=True)
        stderr.print(f"[bold red]error:[/] {escape(str(e))}", highlight=False)
        return 2
    except ConfigError as e:
        return _fail("error", e, same_on_every_rank=True)
    except Preempted as e:
        if not _quiet_copy():  # under torchrun: the first rank of a node says it
            stderr.print(f"stopped: {' '.join(str(e).split())}", highlight=False)
        return Preempted.exit_status
    except DistributedRunError as e:
        if isinstance(e.cause, known):
            return _fail("error", e.cause)  # an error with its fix: the line one process prints
        _fail("error", e)
        if e.details.strip():
            stderr.print(f"[dim]the rank's traceback:\n{escape(e.details)}[/dim]", highlight=False)
        return 2
    except known as e:
        return _fail("error", e)
    except KeyboardInterrupt:
        stderr.print(f"interrupted; continue with `parallelnet train --out {out} --resume` (from its last "
                     "last.pt), or start again without --resume if it has none", highlight=False)
        return 130
    if result is not None:
        v = result.last_val
        stderr.print(
            f"run folder [bold]{result.run_dir}[/bold]: {result.step} steps, {result.epoch} epochs; "
            f"val minADE_5 {v.get('minADE_5', float('nan')):.3f} minADE_10 "
            f"{v.get('minADE_10', float('nan')):.3f} MissRate_5 {v.get('MissRate_5', float('nan')):.3f}; "
            f"best {cfg.train.best_metric} {result.best_value:.4f}"
        )
    return 0


def run(args: argparse.Namespace) -> int:
    """Entry of ``parallelnet train``: 0 when the run trained, 2 with a one-line error (on stderr) when it
    cannot start or continue (a failed write included), 75 when SIGTERM or SIGUSR1 stopped it with its
    state saved (resume it with ``--resume``), 130 when interrupted."""
    from launch.config import ConfigError, to_toml

    try:
        cfg = resolve_config(args)
    except ConfigError as e:
        return _fail("config error", e, same_on_every_rank=True)
    if args.print_config:
        print(to_toml(cfg))
        return 0
    from launch import runs

    out = args.out or runs.default_run_dir(args.config)  # one folder for every rank and restart
    return _train(cfg, args, out)


def main(argv: list[str] | None = None) -> int:
    """``python launch/train.py ...`` / ``torchrun ... launch/train.py ...``: the same as ``parallelnet
    train ...``."""
    parser = argparse.ArgumentParser(
        prog="launch/train.py",
        description=(__doc__ or "").strip().splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))
