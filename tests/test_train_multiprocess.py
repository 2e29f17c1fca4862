"""Two processes on localhost (jax.distributed, coordinator 127.0.0.1), each feeding its half of the global
batch to a (data 2, fsdp 2) mesh over their 4 devices, give the losses of one device; a SIGTERM to one of
them stops both after the same step, with one checkpoint of it; flag errors."""
import json
import os
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

from train import distributed

from model_helpers import ROOT, config_path

STEPS = 2
WORKER_DEADLINE_S = 270  # a worker still running then prints every thread's stack and exits: a hang shows where
# every worker script begins so: process sys.argv[1] of 2, with 2 of the 4 devices
WORKER_PREAMBLE = """
import faulthandler
faulthandler.dump_traceback_later({deadline}, exit=True)
import os, sys, json
sys.path.insert(0, {tests!r})
os.environ["XLA_FLAGS"] = os.environ["XLA_FLAGS"].replace("device_count=8", "device_count=2")
import conftest  # XLA flags (2 devices per process here) and the compile cache
import jax
from train import distributed
assert distributed.initialize("127.0.0.1:{port}", 2, int(sys.argv[1]))
"""
WORKER = """
import test_train_multiprocess as t
print("RESULT " + json.dumps(t.losses({{"data": 2, "fsdp": 2}}, jax.process_index(), jax.process_count())), flush=True)
"""


def losses(mesh_config, process_index: int = 0, process_count: int = 1) -> list[float]:
    """Losses of STEPS train steps on a fixed global batch of 8; this process feeds rows of its share."""
    from svla_jax import sharding
    from svla_jax.config_loader import load_config
    from svla_jax.data.placement import place_on_mesh
    from svla_jax.models.policy import example_batch
    from train import loop

    config = load_config(config_path("semanticvla"))
    setup = loop.build(config, sharding.make_mesh(mesh_config))
    state = setup.init(jax.random.PRNGKey(0))
    batch = jax.device_get(example_batch(setup.model_config, 8, config.prompt_len, config.text_len,
                                         key=jax.random.PRNGKey(1)))
    share = 8 // process_count
    local = {k: v[process_index * share:(process_index + 1) * share] for k, v in batch.items()}
    out = []
    for step in range(STEPS):
        placed = place_on_mesh(local, setup.mesh)
        if step == 0:  # as train.loop does: the processes' first collectives start together
            distributed.compile_together(setup.step, state, placed, jax.random.PRNGKey(2), name="test_step")
        state, metrics = setup.step(state, placed, jax.random.PRNGKey(2))
        out.append(float(metrics["loss"]))
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_workers(body: str, **fields) -> list[subprocess.Popen]:
    """Two processes of one jax.distributed job running WORKER_PREAMBLE + body (formatted with fields)."""
    script = (WORKER_PREAMBLE + body).format(tests=str(ROOT / "tests"), port=_free_port(),
                                             deadline=WORKER_DEADLINE_S, **fields)
    env = dict(os.environ, PYTHONPATH=str(ROOT / "tests") + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return [subprocess.Popen([sys.executable, "-c", script, str(i)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True) for i in range(2)]


def _results(procs: list[subprocess.Popen]) -> list:
    """Each worker's RESULT line (JSON), once every worker has exited 0."""
    results = []
    for proc in procs:
        out, err = proc.communicate(timeout=WORKER_DEADLINE_S + 60)
        assert proc.returncode == 0, err[-6000:]
        results.append(json.loads(next(l for l in out.splitlines() if l.startswith("RESULT "))[len("RESULT "):]))
    return results


def test_two_processes_give_the_loss_of_one():
    procs = _start_workers(WORKER)
    from test_train_step import reference_run  # the same 2 steps on 1 device (cached across the test files)

    reference = reference_run(True)[2]
    for result in _results(procs):
        np.testing.assert_allclose(result, reference, atol=1e-5, rtol=0)
    assert reference[0] != reference[1]


PREEMPTED_WORKER = """
import signal
from train import loop
from svla_jax.config_loader import load_config
from svla_jax.models.policy import SemanticVLAConfig, example_batch
from model_helpers import config_path
index = int(sys.argv[1])
config = load_config(config_path("semanticvla"), ["mesh.data=2", "mesh.fsdp=2", "train.num_steps=8",
                                                  "train.global_batch_size=8", "checkpoint.every_steps=1000"])
batch = jax.device_get(example_batch(SemanticVLAConfig.from_dict(config.model), 8, config.prompt_len,
                                     config.text_len, key=jax.random.PRNGKey(1)))
local = {{k: v[index * 4:(index + 1) * 4] for k, v in batch.items()}}
def batches(start):
    for step in range(start, 10**6):
        if index == 1 and step == 2:  # only process 1 is preempted
            os.kill(os.getpid(), signal.SIGTERM)
        yield local
result = loop.train(config, {workdir!r}, batches=batches, progress=False)
print("RESULT " + json.dumps({{"signal": result.stop_signal, "steps": len(result.losses)}}), flush=True)
"""


def test_sigterm_to_one_process_stops_both_after_the_same_step(tmp_path):
    workdir = tmp_path / "run"
    results = _results(_start_workers(PREEMPTED_WORKER, workdir=str(workdir)))
    assert results[0] == results[1] and results[0]["signal"] == "SIGTERM", results
    assert 3 <= results[0]["steps"] < 8, results  # stopped early, after the step the processes agreed on
    assert sorted(p.name for p in (workdir / "checkpoints").iterdir()) == [str(results[0]["steps"])]


def test_compile_together_leaves_the_call_nothing_to_compile():
    compiles = []

    def count(event, seconds, **kwargs):  # fires also for a persistent-cache hit
        if "backend_compile" in event:
            compiles.append(event)

    double = jax.jit(lambda x, k: x * k, donate_argnums=0)
    args = (jax.numpy.arange(6.0), jax.numpy.float32(3))
    jax.monitoring.register_event_duration_secs_listener(count)
    try:
        distributed.compile_together(double, *args, name="unused")
        assert compiles, "compile_together compiled nothing"
        compiles.clear()
        np.testing.assert_array_equal(double(*args), np.arange(6.0) * 3)
        assert not compiles
    finally:
        jax.monitoring.unregister_event_duration_listener(count)  # the rest of the session's compiles are not ours


def test_distributed_flags_must_come_together():
    with pytest.raises(ValueError, match=r"missing \['--process_id'\]"):
        distributed.initialize("127.0.0.1:1234", 2, None)
    with pytest.raises(ValueError, match="HOST:PORT"):
        distributed.initialize("localhost", 2, 0)
    with pytest.raises(ValueError, match="not in"):
        distributed.initialize("127.0.0.1:1", 2, 2)


def test_cluster_detection(monkeypatch):
    for name in ("SLURM_NTASKS", "SLURM_PROCID", "OMPI_COMM_WORLD_SIZE", "TPU_WORKER_HOSTNAMES"):
        monkeypatch.delenv(name, raising=False)
    assert distributed.detected_cluster() is None
    monkeypatch.setenv("OMPI_COMM_WORLD_SIZE", "4")
    assert distributed.detected_cluster() == "openmpi"
    monkeypatch.setenv("SLURM_NTASKS", "2")
    monkeypatch.setenv("SLURM_PROCID", "1")
    assert distributed.detected_cluster() == "slurm"
