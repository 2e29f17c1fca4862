"""Vectorised LIBERO evaluation: `python -m eval.main --checkpoint DIR [--suite S] [--tasks ...]`.

    python -m eval.main --checkpoint runs/svla                           # LIBERO-Spatial, 10 tasks x 50 trials
    python -m eval.main --checkpoint runs/svla --suite all --out runs/svla/eval
    python -m eval.main --checkpoint ported/oft --config configs/openvla_oft.py --assets runs/x/assets \\
        --suite goal --config.model.attention_impl=xla   # (default 'auto': cuDNN on a GPU in bf16)

Each task runs its trials as parallel MJX worlds (trial i starts from LIBERO's packaged initial state i),
with physics, rendering, the policy and the BDDL success checks in one jitted program
(svla_jax/evaluation/rollout.py); with --programs suite (the default) a process's tasks of one suite share one
program where their scenes allow it (LIBERO-Spatial, LIBERO-Goal). The protocol is SPEC section 4's: 10 wait
steps, the suite's step limit, the whole action chunk executed open loop, 256 px images flipped 180 degrees.
Results go to --out as each program finishes (results.jsonl, a line per task; a rerun with the same --out and
settings resumes after the last finished program's tasks; other settings, such as a workdir whose latest
checkpoint has moved on, are an error), then
summary.json, success_rates.png and per-task frame grids / GIFs (eval/report.py).
Exit status: 0 done, 2 bad arguments or checkpoint.
"""
from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time

def parse(argv: list[str]):
    from svla_jax.config_loader import split_config_args

    rest, overrides = split_config_args(argv)
    p = argparse.ArgumentParser(prog="python -m eval.main", description=__doc__.split("\n")[0],
                                epilog="Model config overrides: --config.model.key=value")
    p.add_argument("--checkpoint", required=True,
                   help="a training workdir (latest step), <workdir>/checkpoints/<step>, or a svla_jax.port output")
    p.add_argument("--config", help="configs/<file>.py[:variant]: required for a ported checkpoint")
    p.add_argument("--assets", help="directory with dataset_statistics.json, llm_tokenizer/, text_tokenizer/ "
                                    "(required for a ported checkpoint)")
    p.add_argument("--suite", default="spatial", help="spatial, object, goal, 10 (or libero_*), or all")
    p.add_argument("--tasks", default="all", help="comma-separated task ids or names of the suite, or all")
    p.add_argument("--trials", type=int, default=50, help="trials per task = parallel worlds (protocol: 50)")
    p.add_argument("--programs", choices=("suite", "task"), default="suite",
                   help="suite: a process's tasks of one suite run as the worlds of one compiled program where "
                        "their scenes allow it (LIBERO-Spatial, LIBERO-Goal; the others fall back to task); "
                        "task: one program per task")
    p.add_argument("--max-steps", type=int, help="control steps after the wait (default: the suite's protocol limit)")
    p.add_argument("--wait-steps", type=int, default=10)
    p.add_argument("--exec-steps", type=int, help="chunk steps executed per policy query (default: the whole chunk)")
    p.add_argument("--image-size", type=int, default=256, help="render size before the policy's resize (protocol: 256)")
    p.add_argument("--center-crop", choices=("auto", "on", "off"), default="auto",
                   help="OpenVLA's eval centre crop (auto: on when the policy trained with augmentation)")
    p.add_argument("--unnorm-key", help="dataset whose statistics (un)normalise (default: the suite's own)")
    p.add_argument("--devices", default="1",
                   help="GPUs to spread each task's trials over, one worker process each (eval/workers.py): "
                        "a count or all")
    p.add_argument("--workers-per-device", type=int, default=1,
                   help="processes per GPU, which share its tasks (eval/workers.py): each task's render context, "
                        "tracing and compiling are host work, so several prepare tasks side by side (each holds "
                        "its own copy of the policy on the GPU)")
    p.add_argument("--worker", help=argparse.SUPPRESS)  # i/n: run trial slice i of n (set by eval/workers.py)
    p.add_argument("--worker-tasks", help=argparse.SUPPRESS)  # key,...: only these tasks (set by eval/workers.py)
    p.add_argument("--video-trials", type=int, default=4, help="trials recorded in each task's GIF (0: none)")
    p.add_argument("--contacts-per-world", type=int,
                   help="the simulator's contact buffer per world (default: svla_jax.sim.Env's; raise it if a "
                        "task row lists buffer_overflow_trials)")
    p.add_argument("--constraints-per-world", type=int,
                   help="the simulator's constraint-row buffer per world (likewise)")
    p.add_argument("--solver", default="default",
                   help="MJX solver preset (svla_jax.sim.env.SOLVER_PRESETS): default (the scene's: 100 Newton "
                        "iterations), fast (10) or safe (20); both kept the 100-step fidelity against robosuite "
                        "within a fifth of the issue's limits on all four suites (docs/SIM.md)")
    p.add_argument("--sleep", choices=("off", "on"), default="off",
                   help="MuJoCo island sleeping: objects at rest leave the physics until the robot touches "
                        "them (fewer contacts and constraint rows per substep); off: LIBERO's physics as it is. "
                        "Its fidelity against robosuite: docs/SIM.md")
    p.add_argument("--sim-cache", help="scene cache directory (default $SVLA_SIM_CACHE or ~/.cache/svla_jax/sim)")
    p.add_argument("--out", help="output directory (default <checkpoint>/eval)")
    p.add_argument("--weights", choices=("inference", "int8", "trained"), default="inference",
                   help="inference: LoRA merged into the base weights and the LLM's q/k/v, gate/up fused "
                   "(the same policy, fewer matmuls); int8: that, with the LLM's layer kernels in weight-only "
                   "int8 (an approximation: compare its success rate with inference's); trained: the "
                   "checkpoint's layout as it is")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(rest), overrides


def _suites(name: str) -> list[str]:
    from svla_jax.sim.tasks import SUITES, suite_key

    return list(SUITES) if name == "all" else [suite_key(name)]


class _QueryBar:
    """A progress bar over one task's policy queries, advanced from the device (jax.debug.callback)."""

    def __init__(self, enabled: bool):
        self.enabled, self.bar = enabled, None

    def start(self, total: int, label: str) -> None:
        if self.enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=label, unit="query", dynamic_ncols=True, leave=False)

    def __call__(self, query_index) -> None:
        if self.bar is not None:
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def _options(args):
    from svla_jax.evaluation.tasks import EvalOptions

    return EvalOptions(max_steps=args.max_steps, wait_steps=args.wait_steps, exec_steps=args.exec_steps,
                       image_size=args.image_size, center_crop=args.center_crop, unnorm_key=args.unnorm_key,
                       video_trials=args.video_trials, sim_cache=args.sim_cache,
                       contacts_per_world=args.contacts_per_world, constraints_per_world=args.constraints_per_world,
                       solver=args.solver, sleep=args.sleep == "on")


def _run_settings(args, overrides: list[str]) -> dict:
    """What a task's result depends on besides the task: recorded in every row, compared on resume."""
    from eval.policy_loading import checkpoint_source

    absolute = lambda path: str(pathlib.Path(path).expanduser().absolute()) if path else None
    return {"checkpoint": checkpoint_source(args.checkpoint), "config": args.config, "assets": absolute(args.assets),
            "config_overrides": sorted(overrides), "weights": args.weights, "trials": args.trials,
            "max_steps": args.max_steps, "wait_steps": args.wait_steps, "exec_steps": args.exec_steps,
            "image_size": args.image_size, "center_crop": args.center_crop, "unnorm_key": args.unnorm_key,
            "solver": args.solver, "sleep": args.sleep, "programs": args.programs, "contacts_per_world": args.contacts_per_world,
            "constraints_per_world": args.constraints_per_world}


def _check_resumable(out: pathlib.Path, rows: list[dict], settings: dict) -> None:
    """Raises ValueError naming each setting in which the finished rows differ from this run's: resuming would mix
    two evaluations in one summary (a workdir's checkpoint that moved on to a later step, other trials...)."""
    from eval.report import RESULTS_FILE

    differ = {}
    for row in rows:
        for key, value in (row.get("settings") or {}).items():
            if key in settings and value != settings[key]:
                differ.setdefault(key, (value, settings[key]))
    if differ:
        listed = "; ".join(f"{key}: {old!r} there, {new!r} now" for key, (old, new) in differ.items())
        raise ValueError(f"{out / RESULTS_FILE} holds tasks evaluated with other settings ({listed}); rerun with "
                         f"those, give another --out, or delete {out} (its results and worker outputs) to start over")
    unchecked = sum("settings" not in row for row in rows)
    if unchecked:
        print(f"warning: {unchecked} finished task(s) in {out / RESULTS_FILE} predate recorded settings; "
              "they are kept unchecked", file=sys.stderr)


def _worker_slice(spec: str, trials: int) -> range:
    from eval.workers import split_trials

    index, _, count = spec.partition("/")
    ranges = split_trials(trials, int(count))
    return ranges[int(index)] if int(index) < len(ranges) else range(0)


def _program_groups(suite: str, tasks: list[int], args) -> list[tuple[str, list[int]]]:
    """(suite, tasks) of each compiled program this process runs, in plan order."""
    from svla_jax.evaluation.tasks import program_groups

    groups = program_groups(suite, tasks, args.sim_cache) if args.programs == "suite" else [[t] for t in tasks]
    return [(suite, group) for group in groups]


def _report_line(number: int, total: int, row: dict) -> str:
    return (f"[{number}/{total}] {row['suite']}/{row['task_id']} {row['task']}: {row['successes']}/{row['trials']} "
            f"({100 * row['success_rate']:.0f}%), {row['env_steps_per_s']:.0f} env-steps/s, "
            + (f"compile {row['compile_seconds']:.0f} s" if len((row.get("program") or {}).get("tasks", [0])) < 2 else
               f"one program of {len(row['program']['tasks'])} tasks: compile {row['program']['compile_seconds']:.0f} s"))


def main(argv: list[str] | None = None) -> int:
    started = time.perf_counter()
    from svla_jax.sim import cpu_flags

    cpu_flags.apply()  # before JAX starts (a no-op once it has)
    cpu_flags.quiet_warp()
    from svla_jax import compile_cache

    compile_cache.enable()  # a rerun (another checkpoint of the config) loads each task's program
    # Warp's buffers and CUDA graphs live outside XLA's pool: a preallocated pool (90% in bench/gpu_run.sh)
    # left too little at 2048 worlds on an 80 GB H100 (2026-12-22, "Warp CUDA error 2: out of memory");
    # without preallocation 2048-8192 worlds ran. Set XLA_PYTHON_CLIENT_PREALLOCATE=true to override.
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    argv = sys.argv[1:] if argv is None else list(argv)
    args, overrides = parse(argv)
    from eval.report import (append_result, plot_success_rates, read_results, save_task_pictures, summarize,
                             task_key, write_summary)
    from eval.workers import device_count, merge_task, plan_workers, run_workers, split_trials, workers_of
    from svla_jax.evaluation.tasks import task_ids

    try:
        plan = [(suite, task) for suite in _suites(args.suite) for task in task_ids(suite, args.tasks, args.sim_cache)]
        from svla_jax.sim.env import SOLVER_PRESETS

        if args.solver not in SOLVER_PRESETS:
            raise ValueError(f"--solver must be one of {', '.join(SOLVER_PRESETS)}, got {args.solver!r}")
        if args.trials < 1:
            raise ValueError(f"--trials must be >= 1, got {args.trials}")
        for flag, least in (("contacts_per_world", 1), ("constraints_per_world", 1), ("max_steps", 1),
                            ("exec_steps", 1), ("wait_steps", 0), ("image_size", 1), ("video_trials", 0)):
            if getattr(args, flag) is not None and getattr(args, flag) < least:
                raise ValueError(f"--{flag.replace('_', '-')} must be >= {least}, got {getattr(args, flag)}")
        if not pathlib.Path(args.checkpoint).exists():
            raise ValueError(f"checkpoint {pathlib.Path(args.checkpoint).absolute()} does not exist; give a training "
                             f"workdir, a <workdir>/checkpoints/<step> directory, or a `python -m svla_jax.port` output")
        devices = 1 if args.worker else len(split_trials(args.trials, device_count(args.devices)))
        if args.workers_per_device < 1:
            raise ValueError(f"--workers-per-device must be >= 1, got {args.workers_per_device}")
        if args.worker_tasks is not None:  # a worker's share of the parent's tasks
            share = set(args.worker_tasks.split(","))
            plan = [(s, t) for s, t in plan if task_key(s, t) in share]
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    out = pathlib.Path(args.out or pathlib.Path(args.checkpoint) / "eval").absolute()
    out.mkdir(parents=True, exist_ok=True)
    done = read_results(out)
    rows = [done[task_key(s, t)] for s, t in plan if task_key(s, t) in done]
    settings = _run_settings(args, overrides)
    try:
        _check_resumable(out, rows, settings)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if rows and not args.worker:
        print(f"resuming in {out}: {len(rows)} of {len(plan)} tasks already evaluated", flush=True)
    todo = [(s, t) for s, t in plan if task_key(s, t) not in done]
    workers = plan_workers(devices, 1 if args.worker else args.workers_per_device, [task_key(*t) for t in todo])
    if todo and len(workers) > 1:
        own = ("--out", "--devices", "--workers-per-device")  # each worker gets its own
        passed = [a for a, b in zip(argv, [None] + argv) if a not in own and b not in own
                  and not a.startswith(tuple(f"{flag}=" for flag in own))]
        code = run_workers(passed, out, workers)
        if code != 0:
            print(f"error: a worker failed (exit status {code}); its output is above, prefixed [worker i/n]",
                  file=sys.stderr)
            return code
        for number, (suite, task) in enumerate(todo, len(rows) + 1):
            row, pictures = merge_task(out, workers_of(workers, task_key(suite, task)), task_key(suite, task))
            row["settings"] = settings
            row["pictures"] = [p.name for p in save_task_pictures(
                out, task_key(suite, task), pictures["final_frames"], pictures["success"],
                pictures["video"][:, :args.video_trials])]
            append_result(out, row)
            rows.append(row)
            print(_report_line(number, len(plan), row), flush=True)
        todo = []
    if todo:
        from eval.policy_loading import PolicyLoadError, load_policy
        from svla_jax.evaluation.tasks import evaluate_tasks
        from svla_jax.config_loader import ConfigError

        trial_ids = _worker_slice(args.worker, args.trials) if args.worker else range(args.trials)
        try:
            policy = load_policy(args.checkpoint, config=args.config, assets=args.assets, overrides=overrides,
                                 inference_layout=args.weights != "trained", int8=args.weights == "int8")
        except (ValueError, ConfigError, PolicyLoadError, FileNotFoundError) as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
        bar = _QueryBar(not args.no_progress)
        groups = [group for suite in dict.fromkeys(s for s, _ in todo)
                  for group in _program_groups(suite, [t for s, t in todo if s == suite], args)]
        number = len(rows)
        for suite, tasks in groups:
            if not trial_ids:
                break
            label = f"{suite}/{','.join(map(str, tasks))}"
            try:
                results = evaluate_tasks(policy, suite, tasks, trial_ids, _options(args),
                                         progress=bar if bar.enabled else None,
                                         on_start=lambda n, label=label: bar.start(n, label))
            except ValueError as error:
                bar.close()
                print(f"error: {error}", file=sys.stderr)
                return 2
            bar.close()
            for row, pictures in results:
                key = task_key(suite, row["task_id"])
                row["settings"] = settings
                if args.worker:
                    import numpy as np

                    np.savez(out / f"{key}.npz", **pictures)  # before the row: a row means its arrays exist
                else:
                    row["pictures"] = [p.name for p in save_task_pictures(
                        out, key, pictures["final_frames"], pictures["success"], pictures["video"])]
                append_result(out, row)
                rows.append(row)
                number += 1
                print(_report_line(number, len(plan), row), flush=True)
    if args.worker:
        return 0
    meta = {"checkpoint": rows[0]["checkpoint"] if rows else str(pathlib.Path(args.checkpoint).absolute()),
            "step": rows[0]["step"] if rows else None, "suite": args.suite, "trials_per_task": args.trials,
            "workers": len(workers), "programs": args.programs,
            "wall_seconds": time.perf_counter() - started}  # this invocation's, compiles and resumed tasks' loading included
    summary = summarize(rows, meta)
    write_summary(out, summary)
    plot_success_rates(out, rows)
    per_suite = ", ".join(f"{s}: {100 * v['success_rate']:.1f}%" for s, v in summary["suites"].items())
    print(f"success rate {100 * summary['success_rate']:.1f}% ({summary['successes']}/{summary['trials']}; "
          f"{per_suite}); results in {out}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
