"""Multi-host start-up: jax.distributed.initialize from explicit flags or the cluster environment.

    initialize(coordinator='10.0.0.1:1234', num_processes=4, process_id=0)   # explicit
    initialize()   # auto: SLURM (SLURM_NTASKS > 1), Open MPI (OMPI_COMM_WORLD_SIZE > 1), Cloud TPU pods
                   # (TPU_WORKER_HOSTNAMES with several hosts); otherwise a single process, nothing to do

On CPU the cross-process collectives use gloo. Each process then sees every device of the job in
jax.devices() and its own in jax.local_devices(); it feeds its local share of each global batch.

`compile_together(step, *args)` compiles a jitted function and waits until every process has compiled
it, so that their first collectives start together (below).
"""
from __future__ import annotations

import os

import jax


def detected_cluster() -> str | None:
    """'slurm', 'openmpi', 'tpu' or None: the multi-process environment this process runs in."""
    if int(os.environ.get("SLURM_NTASKS", "1") or 1) > 1 and "SLURM_PROCID" in os.environ:
        return "slurm"
    if int(os.environ.get("OMPI_COMM_WORLD_SIZE", "1") or 1) > 1:
        return "openmpi"
    hosts = [h for h in os.environ.get("TPU_WORKER_HOSTNAMES", "").split(",") if h]
    if len(hosts) > 1:
        return "tpu"
    return None


def initialize(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None,
               cpu_collectives: str = "gloo") -> bool:
    """Joins the job; True when it is multi-process. Explicit arguments must come all three together."""
    given = {"--coordinator": coordinator, "--num_processes": num_processes, "--process_id": process_id}
    if any(v is not None for v in given.values()):
        missing = [k for k, v in given.items() if v is None]
        if missing:
            raise ValueError(f"multi-process training needs --coordinator, --num_processes and --process_id "
                             f"together; missing {missing} (or give none of them to auto-detect SLURM / Open MPI / TPU)")
        if not 0 <= process_id < num_processes:
            raise ValueError(f"--process_id {process_id} is not in [0, --num_processes={num_processes})")
        if ":" not in coordinator:
            raise ValueError(f"--coordinator {coordinator!r} must be HOST:PORT, e.g. 127.0.0.1:12355")
        _cpu_collectives(cpu_collectives)
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                                   process_id=process_id)
        return num_processes > 1
    cluster = detected_cluster()
    if cluster is None:
        return False
    _cpu_collectives(cpu_collectives)
    jax.distributed.initialize()  # JAX reads the coordinator, process count and id from the cluster
    return jax.process_count() > 1


def compile_together(jitted, *args, name: str, timeout_s: int = 3600) -> None:
    """Compiles `jitted` for `args` now (the next call with them reuses the executable) and, in a
    multi-process job, waits at a coordination-service barrier `name` until every process has compiled.

    Without it the process that compiles first enters the program's first collective and waits there for
    the others, and gloo (CPU) gives up after 30 s whatever the XLA timeout flags say: with jax 0.11 a
    two-process job on two cores failed so ("Gloo context initialization failed: DEADLINE_EXCEEDED").
    The barrier is gRPC, not a device collective, and waits up to `timeout_s`; `name` must be new to the job.
    """
    jitted.lower(*args).compile()
    if jax.process_count() > 1:
        # jax's coordination client: the one barrier that is no device collective (multihost_utils'
        # and Orbax's default sync_global_devices is one, and times out in gloo the same way)
        from jax._src import distributed as jax_distributed

        client = jax_distributed.global_state.client
        if client is None:
            raise RuntimeError(f"{jax.process_count()} processes but no jax.distributed client: start the job "
                               f"with train.distributed.initialize (jax.distributed.initialize)")
        client.wait_at_barrier(name, timeout_in_ms=int(timeout_s * 1000))


def _cpu_collectives(name: str) -> None:
    # Only matters for CPU devices; harmless for GPU / TPU jobs.
    jax.config.update("jax_cpu_collectives_implementation", name)
