"""LIBERO tasks' trials as one jitted rollout: env, prompts, policy I/O, protocol, numbers out.

    results = evaluate_tasks(policy, "spatial", range(10), trial_ids=range(50), options=options)  # one program
    for row, arrays in results: ...

`row` is a task's JSON result line (success rate, steps to success, speed, what was run); `arrays` holds
what the report pictures are made of (final frames, success, video), so that results computed in
several processes (eval/workers.py) can be merged before drawing them. `evaluate_tasks` runs several tasks
of a suite as worlds of one program where their scenes allow it (svla_jax/sim/variants.py: LIBERO-Spatial's
and LIBERO-Goal's tasks share one model) and so compiles once for all of them; `program_groups` says which.
"""
from __future__ import annotations

import dataclasses
import sys
import time
from typing import Callable, Sequence

import numpy as np


@dataclasses.dataclass(frozen=True)
class EvalOptions:
    """The protocol knobs of the CLI (eval/main.py documents each)."""

    max_steps: int | None = None  # None: the suite's protocol limit
    wait_steps: int = 10
    exec_steps: int | None = None  # None: the policy's whole chunk
    image_size: int = 256
    center_crop: str = "auto"  # auto | on | off
    unnorm_key: str | None = None
    video_trials: int = 4
    sim_cache: str | None = None
    contacts_per_world: int | None = None  # the simulator's buffers; None: svla_jax.sim.Env's defaults
    constraints_per_world: int | None = None
    solver: str = "default"  # svla_jax.sim.env.SOLVER_PRESETS
    sleep: bool = False  # MuJoCo island sleeping (svla_jax.sim.env.solver_model)


def task_ids(suite: str, spec: str, cache_dir=None) -> list[int]:
    """The tasks `spec` names in `suite`: 'all' (LIBERO's ten, or without LIBERO the cached ones), or comma-separated
    ids or names; a task named twice (by id and by name, say) is listed once."""
    from svla_jax.sim.tasks import get_task, suite_tasks

    if spec == "all":
        return [task.task_id for task in suite_tasks(suite, cache_dir)]
    ids = [get_task(suite, item.strip(), cache_dir).task_id for item in str(spec).split(",") if item.strip()]
    return list(dict.fromkeys(ids))


def program_groups(suite: str, task_ids: Sequence[int], cache_dir=None) -> list[list[int]]:
    """The tasks of `suite` in groups that can each share one program (svla_jax/sim/variants.py), in task order:
    each task joins the first group whose scenes it is compatible with (LIBERO-Spatial and LIBERO-Goal: one
    group; LIBERO-10: the tasks of each scene together; LIBERO-Object: one group per task)."""
    from svla_jax.sim.scene import load_scene
    from svla_jax.sim.variants import IncompatibleScenesError, differing_fields

    groups: list[list[int]] = []
    scenes = {}
    for task in task_ids:
        scenes[task] = load_scene(suite, task, cache_dir)
        for group in groups:
            try:
                differing_fields([scenes[group[0]], scenes[task]])  # against the group's first: the others are too
            except IncompatibleScenesError:
                continue
            group.append(task)
            break
        else:
            groups.append([task])
    if len(groups) > 1:
        print(f"{suite}: {len(groups)} programs for {len(task_ids)} tasks ({groups})", file=sys.stderr)
    return groups


def evaluate_tasks(policy, suite: str, task_ids: Sequence[int], trial_ids: Sequence[int], options: EvalOptions,
                   progress: Callable | None = None, on_start: Callable[[int], None] | None = None):
    """Trials `trial_ids` of every task in `task_ids` as the worlds of one program (the tasks must share a
    model but for per-world fields: program_groups). Returns [(row, arrays)] in task order; each row's
    seconds and compile_seconds are its share (by worlds) of the program's, which `program` records."""
    program = TaskProgram(policy, suite, task_ids, trial_ids, options, progress=progress)
    if on_start is not None:
        on_start(program.protocol.num_queries)
    return program.run(policy.params)


class TaskProgram:
    """The compiled rollout of tasks' trials, kept to run again with other parameters of the same shapes
    (train.main's evaluations during training compile once): `TaskProgram(...).run(params)`."""

    def __init__(self, policy, suite: str, task_ids: Sequence[int], trial_ids: Sequence[int], options: EvalOptions,
                 progress: Callable | None = None):
        import jax
        import jax.numpy as jnp

        from svla_jax.data.tokenization import tokenize_instructions, tokenize_prompts
        from svla_jax.evaluation.policy import statistics_for
        from svla_jax.evaluation.policy_io import Prompt, make_act_fn, make_instruction_fn
        from svla_jax.evaluation.rollout import Protocol, make_rollout
        from svla_jax.sim import MAX_STEPS, Env
        from svla_jax.sim.scene import load_scene

        trial_ids = np.asarray(list(trial_ids), np.int32)
        task_ids = [int(t) for t in task_ids]
        cameras = ("agentview", "robot0_eye_in_hand")[:policy.model_config.num_images]
        buffers = {name: getattr(options, name) for name in ("contacts_per_world", "constraints_per_world")
                   if getattr(options, name) is not None}
        scenes = [load_scene(suite, t, options.sim_cache) for t in task_ids]
        trials = len(trial_ids)
        env = Env(scenes[0], variants=scenes[1:], image_size=options.image_size, num_worlds=len(scenes) * trials,
                  cameras=cameras, solver=options.solver, sleep=options.sleep, **buffers)
        if trial_ids.max() >= env.states_per_variant:
            raise ValueError(f"--trials {trial_ids.max() + 1} exceeds the {env.states_per_variant} packaged initial "
                             f"states of {suite}/{task_ids[0]}; use at most {env.states_per_variant}")
        languages = [scene.task.language for scene in scenes]
        cfg = policy.config
        prompt_tokens, prompt_mask = tokenize_prompts(policy.tokenizers.llm, languages, int(cfg.prompt_len),
                                                      policy.llm_pad_id)
        text_tokens, text_mask = tokenize_instructions(policy.tokenizers.text, languages, int(cfg.text_len),
                                                       policy.text_pad_id)
        prompt = Prompt(prompt_tokens, prompt_mask, text_tokens, text_mask)
        world_task = np.repeat(np.arange(len(scenes), dtype=np.int32), trials)  # world w: task w // trials
        stats_name, stats = statistics_for(policy, options.unnorm_key, suite)
        augment = bool((cfg.get("data") or {}).get("augment", False))
        center_crop = {"auto": augment, "on": True, "off": False}[options.center_crop]
        act = make_act_fn(policy.model, policy.model_config, stats, prompt, center_crop=center_crop,
                          world_task=world_task)
        video_trials = min(options.video_trials, trials)
        protocol = Protocol(max_steps=options.max_steps or MAX_STEPS[suite],
                            exec_steps=options.exec_steps or policy.model_config.action_chunk,
                            wait_steps=options.wait_steps,
                            video_worlds=tuple(v * trials + i for v in range(len(scenes)) for i in range(video_trials)))
        if protocol.exec_steps > policy.model_config.action_chunk:
            raise ValueError(f"--exec-steps {protocol.exec_steps} exceeds the policy's chunk of "
                             f"{policy.model_config.action_chunk} actions")
        run = make_rollout(env, act, protocol, progress=progress,
                           prepare=make_instruction_fn(policy.model, prompt, world_task=world_task))
        self.indices = jnp.asarray([env.init_index(v, i) for v in range(len(scenes)) for i in trial_ids], jnp.int32)
        t0 = time.perf_counter()
        lowered = run.lower(policy.params, self.indices)
        self.trace_seconds = time.perf_counter() - t0  # tracing and lowering: what a compile-cache hit still pays
        self.compiled = lowered.compile()
        self.compile_seconds = time.perf_counter() - t0
        # not the policy itself: its params would stay alive with the program
        self.source, self.step = policy.source, policy.step
        self.suite, self.task_ids, self.scenes, self.env = suite, task_ids, scenes, env
        self.trial_ids, self.protocol, self.video_trials = trial_ids, protocol, video_trials
        self.center_crop, self.stats_name, self.options = center_crop, stats_name, options
        self.runs = 0

    def run(self, params, step: int | None = None):
        """[(row, arrays)] per task (evaluate_tasks' layout) for `params`; `step` names them in the rows."""
        import jax

        suite, trial_ids, protocol, env = self.suite, self.trial_ids, self.protocol, self.env
        t0 = time.perf_counter()
        result = jax.device_get(jax.block_until_ready(self.compiled(params, self.indices)))
        seconds = time.perf_counter() - t0
        first = self.runs == 0  # later runs reuse the program: no tracing or compiling to count
        self.runs += 1
        compile_s, trace_s = (self.compile_seconds, self.trace_seconds) if first else (0.0, 0.0)
        program = {"tasks": self.task_ids, "worlds": int(env.num_worlds), "seconds": seconds,
                   "compile_seconds": compile_s, "trace_seconds": trace_s}
        trials, video_trials = len(trial_ids), self.video_trials
        share = 1.0 / len(self.scenes)
        results = []
        for v, (task_id, scene) in enumerate(zip(self.task_ids, self.scenes)):
            worlds = slice(v * trials, (v + 1) * trials)
            success, bad = np.asarray(result.success)[worlds], np.asarray(result.bad_action)[worlds]
            if bad.any():
                print(f"warning: the policy gave non-finite actions in trials {trial_ids[bad].tolist()} of "
                      f"{suite}/{task_id} (those steps were not simulated; the trials count as failures)",
                      file=sys.stderr)
                success = success & ~bad
            overflow = np.asarray(result.buffer_overflow)[worlds]
            if overflow.any():
                print(f"warning: trials {trial_ids[overflow].tolist()} of {suite}/{task_id} outgrew the simulator's "
                      f"constraint or contact buffer (--constraints-per-world {env.constraints_per_world}, "
                      f"--contacts-per-world {env.contacts_per_world}); what did not fit was dropped, so their "
                      "physics is suspect (they are counted as they ended): rerun with larger values",
                      file=sys.stderr)
            env_steps = trials * (protocol.wait_steps + protocol.num_queries * protocol.exec_steps)
            row = {"suite": suite, "task_id": task_id, "task": scene.task.name, "language": scene.task.language,
                   "checkpoint": self.source, "step": self.step if step is None else step,
                   "trials": trials, "successes": int(success.sum()), "success_rate": float(success.mean()),
                   "trial_ids": trial_ids.tolist(),
                   "success_steps": np.asarray(result.success_step)[worlds].tolist(),
                   "nonfinite_action_trials": trial_ids[bad].tolist(),
                   "buffer_overflow_trials": trial_ids[overflow].tolist(), "max_steps": protocol.max_steps,
                   "exec_steps": protocol.exec_steps, "wait_steps": protocol.wait_steps,
                   "image_size": self.options.image_size, "center_crop": self.center_crop,
                   "statistics": self.stats_name, "env_steps": int(env_steps),
                   "seconds": seconds * share, "compile_seconds": compile_s * share,
                   "trace_seconds": trace_s * share, "env_steps_per_s": env_steps / (seconds * share),
                   "solver": env.solver, "program": program, "devices": [str(jax.devices()[0])]}
            video = np.asarray(result.video)[:, v * video_trials:(v + 1) * video_trials]
            arrays = {"final_frames": np.asarray(result.final_frames)[worlds], "success": success, "video": video}
            results.append((row, arrays))
        return results
