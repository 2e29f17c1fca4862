"""A clean stop on SIGTERM or Ctrl-C: the loop finishes the step in flight, saves a checkpoint of it and
returns, so a preempted or interrupted run loses no finished step (rerun the same command to resume).

    with StopRequest(report) as stop:
        for step in ...:
            ...                          # dispatch step
            if stop.requested(step + 1):
                ...                      # save a checkpoint of step + 1, then leave the loop
        stop.signal_name                 # 'SIGTERM' / 'SIGINT' once requested, else None

One process: SIGTERM (the scheduler's notice under SLURM, Kubernetes or a spot VM) and the first SIGINT
set a flag that the loop reads after each step. A second SIGINT raises KeyboardInterrupt at once, so an
impatient user is never stuck; nothing more is saved then, and the last checkpoint stays the latest.

Several processes (jax.distributed): every process must save the same step, and a signal reaches one
process at a time, so the flag would disagree between them. JAX's preemption sync point decides there:
the coordination service notes a SIGTERM delivered to any process, and every process returns True at
the same step. SIGINT keeps its default behaviour on several processes.

Handlers can only be installed from the main thread; elsewhere (train() called from a worker thread)
nothing is installed and requested() reports only the multi-process sync point.
"""
from __future__ import annotations

import signal
import threading
from typing import Callable

import jax


class StopRequest:
    """Context manager: installs the handlers on entry, restores the previous ones on exit."""

    def __init__(self, report: Callable[[str], None] = print):
        self.report = report
        self.signal_name: str | None = None
        self._previous: dict[int, object] = {}

    def __enter__(self) -> "StopRequest":
        if jax.process_count() == 1 and threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGTERM, signal.SIGINT):
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc_info) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()

    def _handle(self, signum: int, frame) -> None:
        name = signal.Signals(signum).name
        if self.signal_name is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt  # the second Ctrl-C: stop now, without a checkpoint of the current step
        if self.signal_name is None:
            self.signal_name = name
            self.report(f"{name} received: stopping after the current step and saving a checkpoint of it"
                        f" (press Ctrl-C again to quit at once, without that checkpoint)")

    def requested(self, step: int) -> bool:
        """True when the run should stop after `step` (every process calls this with the same, increasing
        step). On several processes it is a collective decision: call it on every process or on none."""
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            try:
                reached = multihost_utils.reached_preemption_sync_point(step)
            except RuntimeError:  # the preemption service is off (jax_enable_preemption_service=False)
                return False
            if reached and self.signal_name is None:
                self.signal_name = "SIGTERM"
                self.report(f"a process was preempted: every process stops after step {step} and saves it")
            return reached
        return self.signal_name is not None
