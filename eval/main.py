"""Vectorised LIBERO evaluation: `python -m eval.main --checkpoint DIR [--suite S] [--tasks ...]`.

    python -m eval.main --checkpoint runs/svla                           # LIBERO-Spatial, 10 tasks x 50 trials
    python -m eval.main --checkpoint runs/svla --suite all --out runs/svla/eval
    python -m eval.main --checkpoint ported/oft --config configs/openvla_oft.py --assets runs/x/assets \\
        --suite goal --config.model.attention_impl=cudnn

Each task runs its trials as parallel MJX worlds (trial i starts from LIBERO's packaged initial state i),
with physics, rendering, the policy and the BDDL success checks in one jitted program
(eval/rollout.py). The protocol is SPEC section 4's: 10 wait steps, the suite's step limit, the whole
action chunk executed open loop, 256 px images flipped 180 degrees. Results go to --out as each task
finishes (results.jsonl; a rerun with the same --out resumes after the last finished task), then
summary.json, success_rates.png and per-task frame grids / GIFs (eval/report.py).
Exit status: 0 done, 2 bad arguments or checkpoint.
"""
from __future__ import annotations

import argparse
import pathlib
import sys
import time

SUITE_ORDER = ("spatial", "object", "goal", "10")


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
    p.add_argument("--max-steps", type=int, help="control steps after the wait (default: the suite's protocol limit)")
    p.add_argument("--wait-steps", type=int, default=10)
    p.add_argument("--exec-steps", type=int, help="chunk steps executed per policy query (default: the whole chunk)")
    p.add_argument("--image-size", type=int, default=256, help="render size before the policy's resize (protocol: 256)")
    p.add_argument("--center-crop", choices=("auto", "on", "off"), default="auto",
                   help="OpenVLA's eval centre crop (auto: on when the policy trained with augmentation)")
    p.add_argument("--unnorm-key", help="dataset whose statistics (un)normalise (default: the suite's own)")
    p.add_argument("--video-trials", type=int, default=4, help="trials recorded in each task's GIF (0: none)")
    p.add_argument("--sim-cache", help="scene cache directory (default $SVLA_SIM_CACHE or ~/.cache/svla_jax/sim)")
    p.add_argument("--out", help="output directory (default <checkpoint>/eval)")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(rest), overrides


def _suites(name: str) -> list[str]:
    from svla_jax.sim.tasks import suite_key

    return list(SUITE_ORDER) if name == "all" else [suite_key(name)]


def _task_ids(suite: str, spec: str) -> list[int]:
    from svla_jax.sim.tasks import get_task, list_tasks

    if spec == "all":
        return list(range(len(list_tasks(suite))))
    return [get_task(suite, item.strip()).task_id for item in spec.split(",") if item.strip()]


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


def evaluate_task(policy, suite: str, task_id: int, args, out: pathlib.Path, bar: _QueryBar) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from eval.policy_io import Prompt, make_act_fn
    from eval.policy_loading import statistics_for
    from eval.report import save_task_pictures, task_key
    from eval.rollout import Protocol, make_rollout
    from svla_jax.data.tokenization import tokenize_instructions, tokenize_prompts
    from svla_jax.sim import MAX_STEPS, make_env

    cameras = ("agentview", "robot0_eye_in_hand")[:policy.model_config.num_images]
    env = make_env(suite, task_id, image_size=args.image_size, cache_dir=args.sim_cache, num_worlds=args.trials,
                   cameras=cameras)
    if args.trials > env.num_init_states:
        raise ValueError(f"--trials {args.trials} exceeds the {env.num_init_states} packaged initial states of "
                         f"{suite}/{task_id}; use at most {env.num_init_states}")
    language = env.scene.task.language
    cfg = policy.config
    prompt_tokens, prompt_mask = tokenize_prompts(policy.tokenizers.llm, [language], int(cfg.prompt_len),
                                                  policy.llm_pad_id)
    text_tokens, text_mask = tokenize_instructions(policy.tokenizers.text, [language], int(cfg.text_len),
                                                   policy.text_pad_id)
    prompt = Prompt(prompt_tokens[0], prompt_mask[0], text_tokens[0], text_mask[0])
    stats_name, stats = statistics_for(policy, args.unnorm_key, suite)
    augment = bool((cfg.get("data") or {}).get("augment", False))
    center_crop = {"auto": augment, "on": True, "off": False}[args.center_crop]
    act = make_act_fn(policy.model, policy.model_config, stats, prompt, center_crop=center_crop)
    protocol = Protocol(max_steps=args.max_steps or MAX_STEPS[suite],
                        exec_steps=args.exec_steps or policy.model_config.action_chunk,
                        wait_steps=args.wait_steps, video_worlds=args.video_trials)
    if protocol.exec_steps > policy.model_config.action_chunk:
        raise ValueError(f"--exec-steps {protocol.exec_steps} exceeds the policy's chunk of "
                         f"{policy.model_config.action_chunk} actions")
    run = make_rollout(env, act, protocol, progress=bar if bar.enabled else None)
    indices = jnp.arange(args.trials, dtype=jnp.int32)
    t0 = time.perf_counter()
    compiled = run.lower(policy.params, indices).compile()
    compile_s = time.perf_counter() - t0
    bar.start(protocol.num_queries, f"{suite}/{task_id}")
    t0 = time.perf_counter()
    result = jax.block_until_ready(compiled(policy.params, indices))
    seconds = time.perf_counter() - t0
    bar.close()
    success = np.asarray(result.success)
    steps = np.asarray(result.success_step)
    bad = np.asarray(result.bad_action)
    if bad.any():
        print(f"warning: the policy gave non-finite actions in trials {np.flatnonzero(bad).tolist()} of "
              f"{suite}/{task_id} (those steps were not simulated; the trials count as failures)", file=sys.stderr)
        success = success & ~bad
    key = task_key(suite, task_id)
    pictures = save_task_pictures(out, key, np.asarray(result.final_frames), success, np.asarray(result.video))
    env_steps = args.trials * (protocol.wait_steps + protocol.num_queries * protocol.exec_steps)
    return {"suite": suite, "task_id": task_id, "task": env.scene.task.name, "language": language,
            "trials": int(args.trials), "successes": int(success.sum()), "success_rate": float(success.mean()),
            "success_steps": steps.tolist(), "nonfinite_action_trials": np.flatnonzero(bad).tolist(),
            "max_steps": protocol.max_steps, "exec_steps": protocol.exec_steps, "wait_steps": protocol.wait_steps,
            "image_size": args.image_size, "center_crop": center_crop, "statistics": stats_name,
            "env_steps": int(env_steps), "seconds": seconds, "compile_seconds": compile_s,
            "env_steps_per_s": env_steps / seconds, "device": str(jax.devices()[0]),
            "pictures": [p.name for p in pictures]}


def main(argv: list[str] | None = None) -> int:
    from svla_jax.sim import cpu_flags

    cpu_flags.apply()  # before JAX starts (a no-op once it has)
    cpu_flags.quiet_warp()
    args, overrides = parse(sys.argv[1:] if argv is None else argv)
    from eval.policy_loading import PolicyLoadError, load_policy
    from eval.report import append_result, plot_success_rates, read_results, summarize, task_key, write_summary
    from svla_jax.config_loader import ConfigError

    try:
        suites = _suites(args.suite)
        plan = [(suite, task) for suite in suites for task in _task_ids(suite, args.tasks)]
        if args.trials < 1:
            raise ValueError(f"--trials must be >= 1, got {args.trials}")
        policy = load_policy(args.checkpoint, config=args.config, assets=args.assets, overrides=overrides)
    except (ValueError, ConfigError, PolicyLoadError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    out = pathlib.Path(args.out or pathlib.Path(args.checkpoint) / "eval").absolute()
    out.mkdir(parents=True, exist_ok=True)
    done = read_results(out)
    rows = [done[task_key(s, t)] for s, t in plan if task_key(s, t) in done]
    if rows:
        print(f"resuming in {out}: {len(rows)} of {len(plan)} tasks already evaluated", flush=True)
    bar = _QueryBar(not args.no_progress)
    for number, (suite, task) in enumerate(plan, 1):
        if task_key(suite, task) in done:
            continue
        try:
            row = evaluate_task(policy, suite, task, args, out, bar)
        except ValueError as error:
            bar.close()
            print(f"error: {error}", file=sys.stderr)
            return 2
        append_result(out, row)
        rows.append(row)
        print(f"[{number}/{len(plan)}] {suite}/{task} {row['task']}: {row['successes']}/{row['trials']} "
              f"({100 * row['success_rate']:.0f}%), {row['env_steps_per_s']:.0f} env-steps/s, "
              f"compile {row['compile_seconds']:.0f} s", flush=True)
    meta = {"checkpoint": policy.source, "step": policy.step, "suite": args.suite, "trials_per_task": args.trials}
    summary = summarize(rows, meta)
    write_summary(out, summary)
    plot_success_rates(out, rows)
    per_suite = ", ".join(f"{s}: {100 * v['success_rate']:.1f}%" for s, v in summary["suites"].items())
    print(f"success rate {100 * summary['success_rate']:.1f}% ({summary['successes']}/{summary['trials']}; "
          f"{per_suite}); results in {out}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
