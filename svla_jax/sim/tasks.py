"""The four LIBERO suites and their tasks, as LIBERO's benchmark registry lists them.

Suite names are accepted short ('spatial', 'object', 'goal', '10') or long ('libero_spatial', ...);
tasks by index (0-9, LIBERO's order) or by task name. Unknown names raise ValueError listing the
valid ones.
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import io

SUITES = {"spatial": "libero_spatial", "object": "libero_object", "goal": "libero_goal", "10": "libero_10"}

# Episode lengths of the evaluation protocol (SPEC section 4); SemanticVLA runs goal for 320.
MAX_STEPS = {"spatial": 220, "object": 280, "goal": 300, "10": 520}


@dataclasses.dataclass(frozen=True)
class TaskInfo:
    """One LIBERO task: where its BDDL file and packaged initial states live."""

    suite: str  # short suite name, e.g. 'spatial'
    task_id: int  # index in LIBERO's task order
    name: str
    language: str
    bddl_path: str
    init_states_path: str


def suite_key(suite: str) -> str:
    """Short suite name for `suite` ('libero_goal' -> 'goal'); ValueError lists the valid names."""
    name = str(suite)
    if name in SUITES:
        return name
    for short, long in SUITES.items():
        if name == long:
            return short
    valid = ", ".join(f"'{s}'" for s in SUITES) + " (or " + ", ".join(f"'{s}'" for s in SUITES.values()) + ")"
    raise ValueError(f"unknown LIBERO suite {suite!r}; valid suites: {valid}")


@functools.cache
def _suite_tasks(short: str) -> tuple[TaskInfo, ...]:
    import os

    from libero.libero import benchmark, get_libero_path

    with contextlib.redirect_stdout(io.StringIO()):  # LIBERO prints its task order on construction
        bench = benchmark.get_benchmark_dict()[SUITES[short]]()
    tasks = []
    for index in range(bench.get_num_tasks()):
        task = bench.get_task(index)
        tasks.append(TaskInfo(
            suite=short, task_id=index, name=task.name, language=task.language,
            bddl_path=os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file),
            init_states_path=os.path.join(get_libero_path("init_states"), task.problem_folder, task.init_states_file),
        ))
    return tuple(tasks)


def list_tasks(suite: str) -> list[str]:
    """Task names of `suite` in LIBERO's order (index i is task_id i)."""
    return [t.name for t in _suite_tasks(suite_key(suite))]


def get_task(suite: str, task: int | str) -> TaskInfo:
    """The task `task` (index or name) of `suite`; ValueError lists the valid ids and names."""
    tasks = _suite_tasks(suite_key(suite))
    if isinstance(task, str) and not task.isdigit():
        for info in tasks:
            if info.name == task:
                return info
    else:
        index = int(task)
        if 0 <= index < len(tasks):
            return tasks[index]
    listing = "\n".join(f"  {t.task_id}: {t.name}" for t in tasks)
    raise ValueError(f"unknown task {task!r} in LIBERO suite '{suite_key(suite)}'; valid task ids and names:\n{listing}")
