"""Training (SPEC section 2, GitHub issue 5): `python -m train.main --config configs/<file>.py[:variant] --workdir DIR`.

Modules, one concept each:
  main         the CLI (flags, config overrides, exit codes)
  loop         build the setup (model, mesh, shardings, jitted init and step), resume or start, train
  step         the pure train_step(state, batch, rng) -> (state, metrics); jit and pmap forms
  state        TrainState: step, fp32 trainable masters, frozen params, optimizer state
  distributed  jax.distributed.initialize from flags or SLURM / Open MPI / TPU environments
  metrics_log  progress bar, metrics.jsonl, TensorBoard, training_curve.png
Elsewhere: svla_jax/optim.py (AdamW + schedule), svla_jax/sharding.py (mesh, regex sharding rules),
svla_jax/checkpoint.py (Orbax checkpoints with train_state / params / assets items).
"""
