"""The embedded default, end to end with no downloads: generate a LIBERO-format dataset, train the tiny
SemanticVLA on it, evaluate it in MJX LIBERO worlds, print the success rate.

    python -m train.demo                       # runs/demo: data/, run/ (checkpoints, logs), run/eval/
    python -m train.demo --steps 400 --trials 8 --max-steps 80

Each stage is resumable: the dataset is written once, training resumes from its latest checkpoint, and
the evaluation skips finished tasks, so rerunning the command after an interruption picks up where it
stopped. The dataset is synthetic (svla_jax/data/synthetic.py: random-walk actions, drawn images, the
task's real instruction), not demonstrations of the task, so the policy learns the data format and the
pipeline runs for real, but the expected success rate is 0%. The episode is shortened (--max-steps) so
that the demo takes minutes on a laptop CPU; drop --max-steps for LIBERO's protocol length.
"""
from __future__ import annotations

import argparse
import pathlib
import sys

SUITE = "spatial"
DATASET = "libero_spatial_no_noops"


def parse(argv):
    p = argparse.ArgumentParser(prog="python -m train.demo", description=__doc__.split("\n")[0])
    p.add_argument("--workdir", default="runs/demo")
    p.add_argument("--config", default="configs/semanticvla.py:tiny")
    p.add_argument("--task", default="0", help="LIBERO-Spatial task id or name")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--steps", type=int, default=200, help="training steps")
    p.add_argument("--trials", type=int, default=4, help="evaluation trials (parallel MJX worlds)")
    p.add_argument("--max-steps", type=int, default=40, help="control steps per episode (LIBERO-Spatial: 220)")
    p.add_argument("--image-size", type=int, default=112, help="render size (the tiny model takes 56 px)")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def write_data(data_dir: pathlib.Path, language: str, episodes: int) -> None:
    import numpy as np

    from svla_jax.data.synthetic import synthetic_episode
    from svla_jax.data.write import write_dataset

    if (data_dir / DATASET).is_dir():
        print(f"dataset: {data_dir / DATASET} (exists)", flush=True)
        return
    rng = np.random.default_rng(0)
    generated = (synthetic_episode(rng, int(rng.integers(30, 50)), 128, instruction=language,
                                   file_path=f"demo/episode{i}") for i in range(episodes))
    write_dataset(generated, data_dir, DATASET, episodes_per_shard=4)
    print(f"dataset: wrote {episodes} episodes to {data_dir / DATASET}", flush=True)


def main(argv: list[str] | None = None) -> int:
    args = parse(sys.argv[1:] if argv is None else argv)
    from svla_jax.sim import cpu_flags

    cpu_flags.apply()  # MJX on the CPU: before JAX starts
    from svla_jax.config_loader import load_config
    from svla_jax.sim.tasks import get_task

    workdir = pathlib.Path(args.workdir).absolute()
    task = get_task(SUITE, args.task)
    write_data(workdir / "data", task.language, args.episodes)

    from train.loop import train

    overrides = {"data.data_dir": str(workdir / "data"), "data.datasets": DATASET,
                 "data.stats_cache_dir": str(workdir / "stats_cache"), "train.num_steps": args.steps,
                 "checkpoint.every_steps": 50}
    config = load_config(args.config, [f"{k}={v}" for k, v in overrides.items()])
    print(f"training {args.config} for {args.steps} steps in {workdir / 'run'}", flush=True)
    result = train(config, workdir / "run", progress=not args.no_progress)
    if result.losses:
        print(f"training: loss {result.losses[0]:.3f} -> {result.losses[-1]:.3f}", flush=True)

    from eval import main as eval_main

    print(f"evaluating on LIBERO-Spatial task {task.task_id} ({task.language!r}), {args.trials} trials", flush=True)
    return eval_main.main(["--checkpoint", str(workdir / "run"), "--suite", SUITE, "--tasks", str(task.task_id),
                           "--trials", str(args.trials), "--max-steps", str(args.max_steps), "--image-size",
                           str(args.image_size), "--out", str(workdir / "run" / "eval")]
                          + (["--no-progress"] if args.no_progress else []))


if __name__ == "__main__":
    sys.exit(main())
