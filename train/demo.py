"""The embedded default, end to end with no downloads: expert demonstrations generated in MJX, the tiny
SemanticVLA trained on them and evaluated in MJX LIBERO worlds, then the small policy the repository ships
evaluated on the same task.

    python -m train.demo                       # runs/demo: data/, run/ (checkpoints, logs), run/eval/, shipped_eval/
    python -m train.demo --episodes 8 --steps 400 --trials 4

Stages, each resumable (rerunning the command after an interruption picks up where it stopped):
1. `svla_jax.sim.demos`: the scripted privileged-state expert solves LIBERO-Spatial task 0 in `--episodes`
   parallel MJX worlds; the successful episodes become `libero_spatial_no_noops` (RLDS).
2. `train.loop`: the tiny config (CPU-sized: 2 blocks, width <= 64) trains on them for `--steps` steps.
3. `eval.main`: the tiny policy on that task, `--trials` worlds of `--max-steps` control steps. It shows the
   pipeline; a model this small trained for minutes on a handful of episodes is not expected to succeed.
4. `eval.main` on the shipped checkpoint (`--shipped`, trained on the GPU by the project's own commands on
   generated demonstrations of all of LIBERO-Spatial; checkpoints/README.md): `--shipped-trials` trials of
   task `--shipped-task` at the protocol's step limit and 256 px renders. This is the policy that visibly
   succeeds (a frame grid and a GIF of its trials in shipped_eval/).
"""
from __future__ import annotations

import argparse
import pathlib
import sys

SUITE = "spatial"
DATASET = "libero_spatial_no_noops"
SHIPPED = pathlib.Path(__file__).resolve().parent.parent / "checkpoints" / "semanticvla_small_spatial"


def parse(argv):
    p = argparse.ArgumentParser(prog="python -m train.demo", description=__doc__.split("\n")[0])
    p.add_argument("--workdir", default="runs/demo")
    p.add_argument("--config", default="configs/semanticvla.py:tiny")
    p.add_argument("--task", default="0", help="LIBERO-Spatial task id or name")
    p.add_argument("--episodes", type=int, default=4, help="expert episodes (parallel MJX worlds)")
    p.add_argument("--steps", type=int, default=200, help="training steps of the tiny config")
    p.add_argument("--trials", type=int, default=4, help="evaluation trials of the tiny policy (parallel MJX worlds)")
    p.add_argument("--max-steps", type=int, default=40, help="control steps per trial of the tiny policy")
    p.add_argument("--image-size", type=int, default=64, help="render size of the demonstrations and of the tiny "
                                                             "policy's evaluation (the tiny model takes 56 px)")
    p.add_argument("--shipped", default=str(SHIPPED), help="the shipped checkpoint to evaluate ('' to skip)")
    p.add_argument("--shipped-task", default="0", help="LIBERO-Spatial task of the shipped policy's evaluation")
    p.add_argument("--shipped-trials", type=int, default=2)
    p.add_argument("--shipped-max-steps", type=int, help="control steps per trial (default: the protocol's 220)")
    p.add_argument("--shipped-image-size", type=int, default=256, help="render size (protocol: 256)")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(sys.argv[1:] if argv is None else argv)
    from svla_jax.sim import cpu_flags

    cpu_flags.apply()  # MJX on the CPU: before JAX starts
    cpu_flags.quiet_warp()  # Warp's per-module load lines
    from svla_jax.config_loader import load_config
    from svla_jax.sim import demos
    from svla_jax.sim.tasks import get_task

    workdir = pathlib.Path(args.workdir).absolute()
    task = get_task(SUITE, args.task)
    data = workdir / "data"
    if (data / DATASET).is_dir():
        print(f"dataset: {data / DATASET} (exists)", flush=True)
    else:
        print(f"dataset: the scripted expert in {args.episodes} MJX worlds of LIBERO-Spatial task {task.task_id}",
              flush=True)
        report = demos.generate(SUITE, [task.task_id], args.episodes, data, image_size=args.image_size,
                                progress=not args.no_progress)
        row = report["tasks"][str(task.task_id)]
        if not row.get("successes"):
            print(f"error: the expert solved none of the {args.episodes} episodes; nothing to train on",
                  file=sys.stderr)
            return 1
        print(f"dataset: wrote {row['successes']} expert episodes to {data / DATASET}", flush=True)

    from train.loop import train

    overrides = {"data.data_dir": str(data), "data.datasets": DATASET,
                 "data.stats_cache_dir": str(workdir / "stats_cache"), "train.num_steps": args.steps,
                 "checkpoint.every_steps": 50}
    config = load_config(args.config, [f"{k}={v}" for k, v in overrides.items()])
    print(f"training {args.config} for {args.steps} steps in {workdir / 'run'}", flush=True)
    result = train(config, workdir / "run", progress=not args.no_progress)
    if result.losses:
        print(f"training: loss {result.losses[0]:.3f} -> {result.losses[-1]:.3f}", flush=True)

    from eval import main as eval_main

    progress = ["--no-progress"] if args.no_progress else []
    print(f"evaluating the tiny policy on LIBERO-Spatial task {task.task_id} ({task.language!r}), {args.trials} "
          "trials", flush=True)
    code = eval_main.main(["--checkpoint", str(workdir / "run"), "--suite", SUITE, "--tasks", str(task.task_id),
                           "--trials", str(args.trials), "--max-steps", str(args.max_steps), "--image-size",
                           str(args.image_size), "--out", str(workdir / "run" / "eval")] + progress)
    if code or not args.shipped:
        return code
    shipped = pathlib.Path(args.shipped)
    if not (shipped / "params").is_dir():
        print(f"no shipped checkpoint at {shipped}: skipping its evaluation", flush=True)
        return 0
    shipped_task = get_task(SUITE, args.shipped_task)
    print(f"evaluating the shipped small policy {shipped} on LIBERO-Spatial task {shipped_task.task_id} "
          f"({shipped_task.language!r}), {args.shipped_trials} trials", flush=True)
    return eval_main.main(["--checkpoint", str(shipped), "--suite", SUITE, "--tasks", str(shipped_task.task_id),
                           "--trials", str(args.shipped_trials), "--image-size", str(args.shipped_image_size),
                           "--out", str(workdir / "shipped_eval")]
                          + (["--max-steps", str(args.shipped_max_steps)] if args.shipped_max_steps else [])
                          + progress)


if __name__ == "__main__":
    sys.exit(main())
