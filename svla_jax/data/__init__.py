"""RLDS LIBERO data pipeline (TFDS metadata, no TensorFlow; numpy batches, global jax.Arrays on the mesh).

Modules, one concept each (import what you need; importing this package imports nothing heavy):

  config           DataConfig: the plain config the trainer builds from `config.data` (fields documented there)
  pipeline         DataPipeline: datasets -> deterministic host-local batches in the model's layout; iterator(start_step)
  placement        place_on_mesh: local numpy batch -> global jax.Arrays sharded over ('data', 'fsdp')
  rlds             locate_dataset / read_episodes: TFDS RLDS directories -> in-memory EpisodeTable
  features         the LIBERO RLDS feature spec and its check
  statistics       per-dataset statistics, fingerprint-keyed JSON cache, save / load with checkpoints
  normalization    bounds_q99 normalise / un-normalise
  gripper          LIBERO gripper action <-> open fraction (load time and execution time)
  chunking         K-step action chunks padded at episode end
  image_transforms decode, resize, SPEC's training augmentation
  tokenization     prompt and instruction tokenisation; tokenizers from local directories or built from the data
  mixture          mixture names and sampling probabilities
  sampling         index-based sampling as a pure function of (seed, step, process)
  write            Episode + write_dataset (and CLI): episodes -> TFDS RLDS dataset; merge_datasets
  tfrecord         TFRecord files read and written without TensorFlow (CRC-32C framing)
  stats            CLI: raw action / state statistics of datasets
  synthetic        synthetic LIBERO-like episodes for tests and benchmarks
  errors           the exception classes (all derive from DataError)
  tensorflow_cpu   TensorFlow imported with the GPUs hidden (only the tests use it, as a reference)
"""
