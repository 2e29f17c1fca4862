"""The data pipeline without TensorFlow: TFRecord framing against TensorFlow's own, and the writer, reader and
training batches in a process where TensorFlow cannot be imported, equal to the same run with it."""
import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from svla_jax.data import tfrecord
from svla_jax.data.errors import ShardReadError
from svla_jax.data.rlds import locate_dataset, read_episodes
from svla_jax.data.synthetic import synthetic_episodes
from svla_jax.data.write import write_dataset

ROOT = pathlib.Path(__file__).resolve().parent.parent
NO_TF = pathlib.Path(__file__).resolve().parent / "no_tensorflow"


def test_crc32c_known_values_and_python_fallback():
    # RFC 3720 B.4 test vectors of CRC-32C
    assert tfrecord.crc32c(b"\x00" * 32) == 0x8A9136AA
    assert tfrecord.crc32c(bytes(range(32))) == 0x46DD794E
    rng = np.random.default_rng(0)
    for size in (0, 1, 7, 1000):
        data = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
        assert tfrecord.crc32c_python(data) == tfrecord.crc32c(data)


def test_framing_is_tensorflows_byte_for_byte(tmp_path):
    from svla_jax.data.tensorflow_cpu import tf

    records = [b"", b"x", bytes(range(256)) * 41, "é ü".encode()]
    ours, theirs = tmp_path / "ours.tfrecord", tmp_path / "tf.tfrecord"
    with tfrecord.TFRecordWriter(ours) as writer:
        for record in records:
            writer.write(record)
    with tf.io.TFRecordWriter(str(theirs)) as writer:
        for record in records:
            writer.write(record)
    assert ours.read_bytes() == theirs.read_bytes()
    assert list(tfrecord.read_records(theirs)) == records
    assert [r.numpy() for r in tf.data.TFRecordDataset(str(ours))] == records
    assert list(tfrecord.read_records(theirs, skip=1, take=2)) == records[1:3]


def test_corrupt_and_truncated_files_name_the_record(tmp_path):
    path = tmp_path / "a.tfrecord"
    with tfrecord.TFRecordWriter(path) as writer:
        for index in range(3):
            writer.write(bytes([index]) * 100)
    data = bytearray(path.read_bytes())
    data[116 + 12 + 50] ^= 1  # inside record 1's payload
    (tmp_path / "corrupt.tfrecord").write_bytes(bytes(data))
    with pytest.raises(ShardReadError, match=r"corrupt data in record 1 at byte 116"):
        list(tfrecord.read_records(tmp_path / "corrupt.tfrecord"))
    (tmp_path / "short.tfrecord").write_bytes(path.read_bytes()[:-10])
    with pytest.raises(ShardReadError, match=r"record 2 at byte 232 is truncated"):
        list(tfrecord.read_records(tmp_path / "short.tfrecord"))


_WITHOUT_TF = """
import json, sys
import numpy as np
from svla_jax.data.synthetic import synthetic_episodes
from svla_jax.data.write import write_dataset
from svla_jax.data.rlds import locate_dataset, read_episodes
from svla_jax.data.config import DataConfig
from svla_jax.data.pipeline import DataPipeline
out = sys.argv[1]
write_dataset(synthetic_episodes(3, 5, (4, 9), 32), out, "libero_spatial_no_noops", episodes_per_shard=2)
table = read_episodes(locate_dataset(out, "libero_spatial_no_noops"))
config = DataConfig(data_dir=out, datasets=("libero_spatial_no_noops",), image_size=24, batch_size=4,
                    prompt_len=40, text_len=24, stats_cache_dir=out + "/stats", num_workers=2)
with DataPipeline(config, process_index=0, process_count=1) as pipeline:
    batch = pipeline.batch(3)
np.savez(out + "/batch.npz", **batch)
print(json.dumps({"tensorflow_imported": "tensorflow" in sys.modules, "steps": int(table.num_steps),
                  "instructions": list(table.instructions)}))
"""


def test_writer_reader_and_batches_without_tensorflow(tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(NO_TF), str(ROOT), os.environ.get("PYTHONPATH", "")])}
    probe = subprocess.run([sys.executable, "-c", "import tensorflow"], env=env, capture_output=True, text=True)
    assert probe.returncode != 0 and "No module named 'tensorflow'" in probe.stderr
    out = tmp_path / "without_tf"
    done = subprocess.run([sys.executable, "-c", _WITHOUT_TF, str(out)], env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["tensorflow_imported"] is False

    # the same episodes written here, where TensorFlow is importable: the same dataset and the same batch
    from svla_jax.data.config import DataConfig
    from svla_jax.data.pipeline import DataPipeline

    here = tmp_path / "with_tf"
    write_dataset(synthetic_episodes(3, 5, (4, 9), 32), here, "libero_spatial_no_noops", episodes_per_shard=2)
    version = "libero_spatial_no_noops/1.0.0"
    assert json.loads((out / version / "features.json").read_text()) == json.loads((here / version / "features.json").read_text())
    theirs, ours = read_episodes(locate_dataset(out, "libero_spatial_no_noops")), read_episodes(locate_dataset(here, "libero_spatial_no_noops"))
    assert report["steps"] == ours.num_steps and tuple(report["instructions"]) == ours.instructions
    for field in ("actions", "states", "images", "wrist_images", "instruction_ids", "episode_lengths"):
        np.testing.assert_array_equal(getattr(theirs, field), getattr(ours, field), err_msg=field)
    config = DataConfig(data_dir=str(out), datasets=("libero_spatial_no_noops",), image_size=24, batch_size=4,
                        prompt_len=40, text_len=24, stats_cache_dir=str(tmp_path / "stats"), num_workers=2)
    with DataPipeline(config, process_index=0, process_count=1) as pipeline:
        batch = pipeline.batch(3)
    saved = np.load(out / "batch.npz")
    assert sorted(saved.files) == sorted(batch)
    for key in batch:
        np.testing.assert_array_equal(saved[key], batch[key], err_msg=key)


def test_tensorflow_reads_what_the_writer_wrote(tmp_path):
    """TensorFlow's own TFRecordDataset and tfds' parser read the TensorFlow-free writer's shards."""
    import tensorflow_datasets as tfds

    episodes = list(synthetic_episodes(5, 3, (3, 5), 16))
    write_dataset(episodes, tmp_path, "toy", episodes_per_shard=2)
    builder = tfds.builder_from_directory(str(tmp_path / "toy" / "1.0.0"))
    stored = list(builder.as_dataset(split="train", shuffle_files=False))
    assert len(stored) == len(episodes)
    for episode, example in zip(episodes, stored):
        actions = np.stack([s["action"].numpy() for s in example["steps"]])
        np.testing.assert_array_equal(actions, episode.action)
