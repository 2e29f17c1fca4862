"""Evaluation during training: the current parameters rolled out in MJX LIBERO worlds in the training process.

    config.eval.every_steps = 2000        # 0 (the default): off
    config.eval.suite, .tasks, .trials    # e.g. "spatial", "all" (or "0,3"), 10 trials per task

Every `every_steps` steps (and after the last) train.main runs the suite's tasks by the protocol (SPEC section 4,
svla_jax.evaluation) on the parameters it holds: no checkpoint round trip, the same devices. The programs are
compiled before the first step (a bad setting fails there) and reused (the parameters keep their shapes). Each evaluation appends one line
to metrics.jsonl ({"step", "success_rate", "success/<suite>_<task>", "eval_seconds", "time"}), writes the same
scalars to TensorBoard under eval/, and training_curve.png gains a success panel. Off where the simulator
(mujoco, mujoco-mjx, warp-lang) is not installed, with one line saying so.
"""
from __future__ import annotations

import dataclasses
import time

from svla_jax.config_loader import ConfigError

@dataclasses.dataclass(frozen=True)
class EvalSchedule:
    every_steps: int = 0
    suite: str = "spatial"
    tasks: str = "all"
    trials: int = 10
    max_steps: int | None = None  # None: the suite's protocol limit
    image_size: int = 256
    solver: str = "default"
    sim_cache: str | None = None

    @classmethod
    def from_config(cls, config) -> "EvalSchedule":
        section = config.get("eval") if hasattr(config, "get") else None
        values = dict(section) if section else {}
        keys = [field.name for field in dataclasses.fields(cls)]
        unknown = sorted(set(values) - set(keys))
        if unknown:
            raise ConfigError(f"unknown eval config key(s) {unknown}; the keys are {keys}")
        schedule = cls(**values)
        if schedule.every_steps < 0 or schedule.trials < 1:
            raise ConfigError(f"eval.every_steps must be >= 0 and eval.trials >= 1, got {schedule.every_steps} and "
                             f"{schedule.trials}")
        return schedule

    def due(self, done: int, num_steps: int) -> bool:
        """Whether to evaluate after `done` steps."""
        return self.every_steps > 0 and (done % self.every_steps == 0 or done == num_steps)


def simulator_missing() -> str | None:
    """Why the MJX simulator cannot run here, or None."""
    try:
        import mujoco  # noqa: F401
        from mujoco import mjx  # noqa: F401
        import warp  # noqa: F401
    except ImportError as error:
        return f"{error.name or error} is not installed"
    return None


class TrainingEvaluator:
    """Builds a policy from the training state and evaluates it (see the module docstring)."""

    def __init__(self, schedule: EvalSchedule, config, model, model_config, pipeline, workdir):
        from svla_jax.data.tokenization import resolve_pad_id
        from svla_jax.evaluation.tasks import EvalOptions, program_groups, task_ids
        from svla_jax.sim.tasks import suite_key

        self.schedule, self.config, self.model, self.model_config = schedule, config, model, model_config
        self.workdir = workdir
        suite = suite_key(schedule.suite)
        tasks = task_ids(suite, schedule.tasks, schedule.sim_cache)
        self.suite, self.groups = suite, program_groups(suite, tasks, schedule.sim_cache)
        self.statistics, self.tokenizers = pipeline.statistics, pipeline.tokenizers
        self.pad_ids = (resolve_pad_id(pipeline.tokenizers.llm, pipeline.config.llm_pad_id, "llm_pad_id"),
                        resolve_pad_id(pipeline.tokenizers.text, pipeline.config.text_pad_id, "text_pad_id"))
        self.options = EvalOptions(max_steps=schedule.max_steps, image_size=schedule.image_size, video_trials=0,
                                   sim_cache=schedule.sim_cache, solver=schedule.solver)
        self.programs = None  # compiled by prepare()

    def describe(self) -> str:
        s = self.schedule
        return (f"every {s.every_steps} steps, {s.suite} tasks {[t for g in self.groups for t in g]}, "
                f"{s.trials} trials each, in {len(self.groups)} program(s)")

    def _policy(self, params, step: int | None):
        from svla_jax.evaluation.policy import LoadedPolicy

        return LoadedPolicy(config=self.config, model_config=self.model_config, model=self.model, params=params,
                            statistics=self.statistics, tokenizers=self.tokenizers, llm_pad_id=self.pad_ids[0],
                            text_pad_id=self.pad_ids[1], source=f"{self.workdir} (training)", step=step)

    def prepare(self, params) -> float:
        """Compiles the programs (at the start of training, so that a bad eval setting fails before any step
        is spent); returns the seconds it took."""
        from svla_jax.evaluation.tasks import TaskProgram

        started = time.perf_counter()
        policy = self._policy(params, None)
        self.programs = [TaskProgram(policy, self.suite, group, range(self.schedule.trials), self.options)
                         for group in self.groups]
        return time.perf_counter() - started

    def __call__(self, params, step: int) -> dict:
        """{"step", "success_rate", "success/<suite>_<task>", "eval_seconds"} of the parameters after batch `step`
        (0-based, as metrics.jsonl's lines count: step + 1 updates done)."""
        started = time.perf_counter()
        if self.programs is None:
            self.prepare(params)
        rows = [row for program in self.programs for row, _ in program.run(params, step=step)]
        record = {"step": step, "success_rate": sum(r["successes"] for r in rows) / sum(r["trials"] for r in rows)}
        record.update({f"success/{r['suite']}_{r['task_id']:02d}": r["success_rate"] for r in rows})
        record["eval_seconds"] = round(time.perf_counter() - started, 3)
        return record


def make_evaluator(config, model, model_config, pipeline, workdir, report) -> TrainingEvaluator | None:
    """The evaluator config.eval asks for, or None (off, no simulator, batches not from the data pipeline, or
    several processes), saying why when it was asked for."""
    import jax

    schedule = EvalSchedule.from_config(config)
    if not schedule.every_steps:
        return None
    why = simulator_missing()
    if why is None and pipeline is None:
        why = "the batches do not come from the data pipeline (no statistics or tokenizers to evaluate with)"
    if why is None and jax.process_count() > 1:
        why = f"{jax.process_count()} processes (evaluation during training runs in one)"
    if why is not None:
        report(f"evaluation during training is off: {why}")
        return None
    return TrainingEvaluator(schedule, config, model, model_config, pipeline, workdir)


def on_one_device(params):
    """The parameters on the first device: MJX-warp's renderer and contact buffer live on one."""
    import jax

    if jax.device_count() == 1:
        return params
    return jax.device_put(params, jax.devices()[0])
