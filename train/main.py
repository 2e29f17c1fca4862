"""Training CLI (SPEC section 2; GitHub issue 5).

    python -m train.main --config configs/<file>.py[:variant] --workdir DIR [--config.key=value ...]
        [--coordinator HOST:PORT --num_processes N --process_id I]

Trains the config to config.train.num_steps, writing DIR/checkpoints/<step>/{train_state,params,assets},
DIR/metrics.jsonl, DIR/tensorboard/ and DIR/training_curve.png. Rerunning the same command in the same
DIR resumes from the latest good checkpoint. `--config.init_from=PORT_DIR` starts from a checkpoint made
by `python -m svla_jax.port`. Multi-host: give the three process flags on every host, or none of them
under SLURM / Open MPI / a TPU pod (detected from the environment). SIGTERM (preemption) or Ctrl-C
stops the run after the step in flight and saves a checkpoint of it; a second Ctrl-C quits at once.
Exit status 0 on success, 1 when the loss became NaN / inf (the message names the step), 2 on a usage
error (a bad config, a missing or malformed dataset, an unusable init_from), 128 + the signal number
(143 SIGTERM, 130 SIGINT) when a signal stopped the run.

Examples:
    python -m train.main --config configs/semanticvla.py --workdir runs/svla \\
        --config.data.data_dir=$HOME/tensorflow_datasets/modified_libero_rlds
    python -m train.main --config configs/semanticvla.py:tiny --workdir /tmp/tiny \\
        --config.data.data_dir=/tmp/data --config.data.datasets=suite_a --config.train.num_steps=50
"""
from __future__ import annotations

import argparse
import os
import signal
import sys

from svla_jax.config_loader import ConfigError, load_config, split_config_args


def parse(argv: list[str]):
    rest, overrides = split_config_args(argv)
    parser = argparse.ArgumentParser(prog="python -m train.main", description=__doc__.split("\n")[0],
                                     epilog="Any config value: --config.section.key=value")
    parser.add_argument("--config", required=True, help="configs/<file>.py[:variant]")
    parser.add_argument("--workdir", required=True, help="run directory (checkpoints, logs); reused to resume")
    parser.add_argument("--coordinator", help="HOST:PORT of process 0 (multi-host)")
    parser.add_argument("--num_processes", type=int)
    parser.add_argument("--process_id", type=int)
    parser.add_argument("--no_progress", action="store_true", help="no progress bar (logs still written)")
    return parser.parse_args(rest), overrides


def main(argv: list[str] | None = None) -> int:
    args, overrides = parse(sys.argv[1:] if argv is None else argv)
    try:
        config = load_config(args.config, overrides)
    except ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if int((config.get("eval") or {}).get("every_steps") or 0) > 0:
        # MJX-warp allocates outside XLA's pool (as eval.main, which sets the same): leave it room
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    from train import distributed

    distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    from svla_jax import compile_cache

    compile_cache.enable()  # a resumed or repeated run loads its compiled steps
    from svla_jax.data.errors import DataError
    from train.loop import InitFromError, NonFiniteLossError, train

    try:
        result = train(config, args.workdir, progress=not args.no_progress)
    except NonFiniteLossError as error:
        print(f"error: {error}", file=sys.stderr, flush=True)
        return 1
    except (ConfigError, DataError, InitFromError) as error:  # the message names the bad value and the fix
        print(f"error: {error}", file=sys.stderr, flush=True)
        return 2
    except KeyboardInterrupt:  # the second Ctrl-C: the step in flight was not saved
        print(f"interrupted: the latest checkpoint in {args.workdir}/checkpoints is kept; rerun the same "
              f"command to resume from it", file=sys.stderr, flush=True)
        return 128 + int(signal.SIGINT)
    if result.stop_signal is not None:
        return 128 + int(signal.Signals[result.stop_signal])
    return 0


if __name__ == "__main__":
    sys.exit(main())
