"""Expert demonstrations in MJX, written as LIBERO RLDS datasets.

    python -m svla_jax.sim.demos --suite spatial --episodes-per-task 50 --out DATA_DIR
    python -m svla_jax.sim.demos --suite object --tasks 0,3 --episodes-per-task 8 --image-size 128 --out D --keep-noops

Per task, all episodes run as parallel MJX worlds in one jitted program: episode i starts from LIBERO's
packaged initial state `i mod 50`, waits LIBERO's 10 steps, then the scripted privileged-state expert
(svla_jax/sim/expert.py) acts until the task's BDDL goal holds or the suite's step limit; both cameras are
rendered at every step, in the orientation LIBERO's RLDS data and the evaluation use (flipped 180 degrees).
Only successful episodes are written, ending at their first successful step, as OpenVLA's regenerated data:
`libero_<suite>_no_noops` (OpenVLA's no-op filter: steps whose arm command is ~0 and whose gripper
command did not change are dropped) and, with --keep-noops, the unfiltered episodes as `libero_<suite>`.
`episode_metadata` holds file_path, task_index and init_state_index, so any episode can be replayed.

Resumable: each finished task is kept as its own part under <out>/.demos-parts/ and a rerun skips it; the
suite's dataset is assembled from the parts at the end. A report per suite, <out>/demos_<suite>.json, holds
attempts, successes and episode lengths per task. `--workers N` deals the tasks over N processes. No
TensorFlow is needed (svla_jax/data/tfrecord.py).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import sys
import time

import numpy as np

NOOP_THRESHOLD = 1e-4  # OpenVLA's regenerate_libero_dataset.py
PARTS_DIR = ".demos-parts"


def is_noop(action: np.ndarray, previous: np.ndarray | None) -> bool:
    """OpenVLA's rule: the arm command is ~0 and the gripper command is the previous step's."""
    still = float(np.linalg.norm(action[:-1])) < NOOP_THRESHOLD
    return still if previous is None else still and action[-1] == previous[-1]


def keep_mask(actions: np.ndarray) -> np.ndarray:
    """bool [T]: the steps OpenVLA's no-op filter keeps."""
    return np.array([not is_noop(a, actions[t - 1] if t else None) for t, a in enumerate(actions)], bool)


def dataset_name(suite: str, keep_noops: bool) -> str:
    from svla_jax.sim.tasks import SUITES

    return SUITES[suite] + ("" if keep_noops else "_no_noops")


@dataclasses.dataclass
class TaskRollouts:
    """One task's expert rollouts (host arrays; W worlds, T recorded steps, V cameras, S pixels)."""

    images: np.ndarray  # uint8 [W, T, V, S, S, 3] observation at each step (before its action)
    proprio: np.ndarray  # float32 [W, T, 8]
    joint_pos: np.ndarray  # float32 [W, T, 7]
    actions: np.ndarray  # float32 [W, T, 7]
    success_step: np.ndarray  # int32 [W]: steps to success (the episode's length), -1 if never
    init_indices: np.ndarray  # int32 [W]
    seconds: float  # rollout wall time (compile excluded)
    compile_seconds: float


def make_segment(env, plan, length: int):
    """jit: (states, memory) -> (states, memory, records) over `length` control steps of every world."""
    import jax

    from svla_jax.sim import expert

    step_batch = jax.vmap(env.step)
    act = jax.vmap(lambda memory, data: expert.act(plan, memory, expert.read_scene(plan, data)))

    def control(carry, _):
        states, memory = carry
        images = env.render(states)  # [W, V, S, S, 3]
        observed = jax.vmap(env.observe)(states)
        action, memory = act(memory, states.data)
        states = step_batch(states, action)
        return (states, memory), (images, observed["proprio"], observed["joint_pos"], action, env.success(states))

    def segment(states, memory):
        (states, memory), records = jax.lax.scan(control, (states, memory), None, length=length)
        return states, memory, records

    return jax.jit(segment)


def rollout_task(env, plan, keys, init_indices, max_steps: int, wait_steps: int = 10, segment_steps: int = 20,
                 progress=None) -> TaskRollouts:
    """Runs the expert in env's num_worlds worlds until every one has succeeded or max_steps have passed."""
    import jax
    import jax.numpy as jnp

    from svla_jax.evaluation.rollout import WAIT_ACTION
    from svla_jax.sim import expert

    worlds = env.num_worlds
    env.renderer()  # the render context, built outside the trace
    step_batch = jax.jit(jax.vmap(env.step))

    @jax.jit
    def start(indices, keys):
        states = jax.vmap(env.reset)(indices)
        wait = jnp.broadcast_to(jnp.asarray(WAIT_ACTION, jnp.float32), (worlds, 7))
        states, _ = jax.lax.scan(lambda s, _: (step_batch(s, wait), None), states, None, length=wait_steps)
        return states, jax.vmap(lambda k: expert.init_memory(plan, k))(keys)

    segment = make_segment(env, plan, segment_steps)
    indices = jnp.asarray(init_indices, jnp.int32)
    t0 = time.perf_counter()
    states, memory = start(indices, keys)
    compiled = segment.lower(states, memory).compile()
    compile_seconds = time.perf_counter() - t0
    t0 = time.perf_counter()
    chunks, success_step = [], np.full(worlds, -1, np.int32)
    for first in range(0, max_steps, segment_steps):
        states, memory, records = compiled(states, memory)
        images, proprio, joint_pos, actions, success = jax.device_get(records)
        chunks.append((images, proprio, joint_pos, actions))
        steps = first + np.arange(1, segment_steps + 1)
        for world in np.flatnonzero(success_step < 0):
            hits = np.flatnonzero(success[:, world] & (steps <= max_steps))
            if len(hits):
                success_step[world] = steps[hits[0]]
        if progress is not None:
            progress(min(first + segment_steps, max_steps), int((success_step >= 0).sum()))
        if (success_step >= 0).all():
            break
    env.check_buffers(states)
    join = lambda k: np.concatenate([c[k] for c in chunks], 0).swapaxes(0, 1)  # noqa: E731  [W, T, ...]
    return TaskRollouts(images=join(0), proprio=join(1), joint_pos=join(2), actions=join(3),
                        success_step=success_step, init_indices=np.asarray(init_indices, np.int32),
                        seconds=time.perf_counter() - t0, compile_seconds=compile_seconds)


def episodes_of(rollouts: TaskRollouts, suite: str, task_id: int, language: str, filter_noops: bool):
    """The successful worlds as write.Episode, cut at their first successful step (no-ops dropped if asked)."""
    from svla_jax.data.write import Episode

    for world in np.flatnonzero(rollouts.success_step > 0):
        length = int(rollouts.success_step[world])
        actions = rollouts.actions[world, :length]
        keep = keep_mask(actions) if filter_noops else np.ones(length, bool)
        init = int(rollouts.init_indices[world])
        yield Episode(image=rollouts.images[world, :length, 0][keep],
                      wrist_image=rollouts.images[world, :length, 1][keep],
                      state=rollouts.proprio[world, :length][keep], joint_state=rollouts.joint_pos[world, :length][keep],
                      action=actions[keep], instruction=language,
                      file_path=f"svla_jax.sim.demos/{suite}/task{task_id:02d}/world{world:03d}_init{init:02d}",
                      metadata={"task_index": int(task_id), "init_state_index": init})


def _part_dirs(out: pathlib.Path, names, task_id: int) -> list[pathlib.Path]:
    return [out / PARTS_DIR / name / f"task{task_id:02d}" for name in names]


def _row_path(out: pathlib.Path, suite: str, task_id: int) -> pathlib.Path:
    return out / PARTS_DIR / f"{suite}_task{task_id:02d}.json"


def generate_task(suite: str, task_id: int, episodes_per_task: int, out: pathlib.Path, names, settings: dict,
                  cache_dir=None, progress: bool = True) -> dict:
    """Rolls out one task's episodes and writes its part of each dataset; returns the task's report row."""
    import jax

    from svla_jax.data.write import write_dataset
    from svla_jax.sim import MAX_STEPS, Env, expert, load_scene

    scene = load_scene(suite, task_id, cache_dir)
    try:
        plan = expert.plan_task(scene)
    except expert.UnsupportedTaskError as error:
        print(f"{suite}/{task_id}: skipped: {error}", flush=True)
        return {"task": scene.task.name, "language": scene.task.language, "skipped": str(error)}
    env = Env(scene, num_worlds=episodes_per_task, image_size=settings["image_size"], solver=settings["solver"])
    keys = jax.random.split(jax.random.fold_in(jax.random.key(settings["seed"]), task_id), episodes_per_task)
    init_indices = np.arange(episodes_per_task) % env.num_init_states
    bar = _progress_bar(progress, f"{suite}/{task_id}", MAX_STEPS[suite])
    rollouts = rollout_task(env, plan, keys, init_indices, MAX_STEPS[suite], progress=bar)
    bar(None, None)
    succeeded = rollouts.success_step > 0
    lengths = rollouts.success_step[succeeded]
    row = {"task": scene.task.name, "language": scene.task.language, "attempts": episodes_per_task,
           "successes": int(succeeded.sum()), "success_rate": float(succeeded.mean()),
           "length_mean": float(lengths.mean()) if len(lengths) else None,
           "length_min": int(lengths.min()) if len(lengths) else None,
           "length_max": int(lengths.max()) if len(lengths) else None,
           "failed_init_states": rollouts.init_indices[~succeeded].tolist(),
           "rollout_seconds": rollouts.seconds, "compile_seconds": rollouts.compile_seconds}
    print(f"{suite}/{task_id}: {row['successes']}/{episodes_per_task} successful ({scene.task.language}); steps "
          f"{row['length_min']}-{row['length_max']}, rollout {rollouts.seconds:.1f} s after "
          f"{rollouts.compile_seconds:.1f} s of compiling", flush=True)
    for name, part in zip(names, _part_dirs(out, names, task_id)):
        if row["successes"]:
            episodes = episodes_of(rollouts, suite, task_id, scene.task.language, filter_noops=name.endswith("_no_noops"))
            write_dataset(episodes, part.parent, part.name, overwrite=True, episodes_per_shard=16)
    return row


def generate(suite: str, task_ids, episodes_per_task: int, out, image_size: int = 256, keep_noops: bool = False,
             seed: int = 0, cache_dir=None, solver: str = "default", progress: bool = True, workers: int = 1,
             merge: bool = True) -> dict:
    """Writes the suite's demonstration dataset(s) under `out` (see the module docstring); returns the report.

    workers > 1: the tasks still to do are dealt over that many processes (on a GPU they share it: a task's
    scene set-up and compiling are host work, so several tasks prepare at once)."""
    from svla_jax.data.write import merge_datasets

    out = pathlib.Path(out).absolute()
    names = [dataset_name(suite, False)] + ([dataset_name(suite, True)] if keep_noops else [])
    settings = {"episodes_per_task": episodes_per_task, "image_size": image_size, "seed": seed, "solver": solver,
                "keep_noops": keep_noops}
    settings_path = out / PARTS_DIR / f"{suite}_settings.json"
    if settings_path.is_file() and json.loads(settings_path.read_text()) != settings:
        raise ValueError(f"{out} holds parts of {suite} demonstrations made with {settings_path.read_text()}, not "
                         f"{json.dumps(settings)}: use another --out, or delete {out / PARTS_DIR} to start again")
    settings_path.parent.mkdir(parents=True, exist_ok=True)
    if not settings_path.is_file():  # written whole, then renamed: worker processes read it meanwhile
        temporary = settings_path.with_suffix(f".{os.getpid()}.tmp")
        temporary.write_text(json.dumps(settings))
        os.replace(temporary, settings_path)
    todo = []
    for task_id in task_ids:
        row_path = _row_path(out, suite, task_id)
        if row_path.is_file():
            row = json.loads(row_path.read_text())
            print(f"{suite}/{task_id}: done before ({row.get('successes', 'skipped')})", flush=True)
        else:
            todo.append(task_id)
    if workers > 1 and len(todo) > 1:
        _run_workers(suite, todo, min(workers, len(todo)), out, episodes_per_task, image_size, keep_noops, seed,
                     cache_dir, solver)
    else:
        for task_id in todo:
            row = generate_task(suite, task_id, episodes_per_task, out, names, settings, cache_dir, progress)
            _row_path(out, suite, task_id).write_text(json.dumps(row, indent=1))  # last: marks the task done
    rows = {str(t): json.loads(_row_path(out, suite, t).read_text()) for t in task_ids
            if _row_path(out, suite, t).is_file()}
    report = {"suite": suite, "settings": settings, "tasks": rows}
    if merge:
        (out / f"demos_{suite}.json").write_text(json.dumps(report, indent=1))
        for name in names:
            parts = [p / "1.0.0" for t in task_ids for p in _part_dirs(out, [name], t)
                     if (p / "1.0.0" / "dataset_info.json").is_file()]
            if parts:
                final = merge_datasets(parts, out, name, overwrite=True,
                                       description=f"Scripted expert demonstrations of LIBERO {suite} in MJX "
                                                   "(svla_jax.sim.demos)")
                print(f"wrote {final}", flush=True)
    return report


def _run_workers(suite, task_ids, workers, out, episodes_per_task, image_size, keep_noops, seed, cache_dir, solver):
    """Runs the tasks in `workers` child processes of this CLI (round-robin), waits, raises if one failed."""
    import subprocess

    procs = []
    for index in range(workers):
        share = task_ids[index::workers]
        command = [sys.executable, "-m", "svla_jax.sim.demos", "--suite", suite, "--tasks", ",".join(map(str, share)),
                   "--episodes-per-task", str(episodes_per_task), "--image-size", str(image_size), "--seed", str(seed),
                   "--solver", solver, "--out", str(out), "--no-progress", "--no-merge"]
        command += (["--keep-noops"] if keep_noops else []) + (["--sim-cache", str(cache_dir)] if cache_dir else [])
        procs.append((share, subprocess.Popen(command)))
    failed = [share for share, proc in procs if proc.wait() != 0]
    if failed:
        raise RuntimeError(f"demonstration workers for tasks {failed} failed (their output is above); rerun the "
                           "same command to resume")


def _progress_bar(enabled: bool, label: str, total: int):
    """progress(steps, successes); progress(None, None) closes it."""
    if not enabled:
        return lambda steps, successes: None
    from tqdm import tqdm

    bar = tqdm(total=total, desc=label, unit="step", leave=False, dynamic_ncols=True)

    def update(steps, successes):
        if steps is None:
            bar.close()
            return
        bar.update(steps - bar.n)
        bar.set_postfix(successes=successes)

    return update


def parse(argv):
    p = argparse.ArgumentParser(prog="python -m svla_jax.sim.demos", description=__doc__.split("\n")[0])
    p.add_argument("--suite", required=True, help="spatial, object, goal or 10 (or libero_*)")
    p.add_argument("--tasks", default="all", help="comma-separated task ids of the suite, or all")
    p.add_argument("--episodes-per-task", type=int, default=50, help="attempts per task (parallel worlds)")
    p.add_argument("--image-size", type=int, default=256, help="camera images' side in pixels (OpenVLA's data: 256)")
    p.add_argument("--keep-noops", action="store_true", help="also write the unfiltered episodes as libero_<suite>")
    p.add_argument("--seed", type=int, default=0, help="base of the expert's per-episode perturbations")
    p.add_argument("--solver", default="default", help="MJX solver preset (svla_jax.sim.env.SOLVER_PRESETS)")
    p.add_argument("--sim-cache", help="scene cache directory (default $SVLA_SIM_CACHE or ~/.cache/svla_jax/sim)")
    p.add_argument("--out", required=True, help="TFDS data directory to write the dataset(s) into")
    p.add_argument("--workers", type=int, default=1,
                   help="processes the tasks are dealt over (on one GPU they share it; each task's set-up and "
                        "compiling are host work)")
    p.add_argument("--no-merge", action="store_true", help=argparse.SUPPRESS)  # a worker: parts only
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse(sys.argv[1:] if argv is None else argv)
    from svla_jax.sim import cpu_flags

    cpu_flags.apply()
    cpu_flags.quiet_warp()
    from svla_jax import compile_cache

    compile_cache.enable()
    from svla_jax.sim.tasks import get_task, suite_key, suite_tasks

    try:
        suite = suite_key(args.suite)
        if args.tasks == "all":
            task_ids = [t.task_id for t in suite_tasks(suite, args.sim_cache)]
        else:
            task_ids = list(dict.fromkeys(get_task(suite, item.strip(), args.sim_cache).task_id
                                          for item in args.tasks.split(",") if item.strip()))
        for flag, least in (("episodes_per_task", 1), ("image_size", 8), ("workers", 1)):
            if getattr(args, flag) < least:
                raise ValueError(f"--{flag.replace('_', '-')} must be >= {least}, got {getattr(args, flag)}")
        generate(suite, task_ids, args.episodes_per_task, args.out, image_size=args.image_size,
                 keep_noops=args.keep_noops, seed=args.seed, cache_dir=args.sim_cache, solver=args.solver,
                 progress=not args.no_progress, workers=args.workers, merge=not args.no_merge)
    except (ValueError, RuntimeError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
