"""Bad input is an error that names what is wrong; nothing is skipped silently."""
import dataclasses
import json
import shutil

import numpy as np
import pytest

from svla_jax.data.config import DataConfig
from svla_jax.data.errors import (
    DataConfigError,
    DataError,
    DatasetNotFoundError,
    EpisodeFormatError,
    FeatureSpecError,
    ImageDecodeError,
    NonFiniteValueError,
    ShardReadError,
    TokenLengthError,
)
from svla_jax.data.pipeline import DataPipeline
from svla_jax.data.rlds import locate_dataset, read_episodes
from svla_jax.data.synthetic import synthetic_episode, synthetic_episodes
from svla_jax.data.write import Episode, write_dataset


@pytest.fixture(scope="module")
def good_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("good")
    write_dataset(synthetic_episodes(seed=40, num_episodes=4, steps=(3, 5), image_size=16), root, "good_a", episodes_per_shard=2)
    write_dataset(synthetic_episodes(seed=41, num_episodes=2, steps=(3, 5), image_size=16), root, "good_b")
    return root


def _copy(good_dir, tmp_path, name="good_a"):
    shutil.copytree(good_dir / name, tmp_path / name)
    return tmp_path / name / "1.0.0"


def _config(data_dir, tmp_path, **kwargs):
    values = dict(data_dir=str(data_dir), datasets=("good_a",), image_size=16, chunk_size=2, prompt_len=40,
                  text_len=24, batch_size=4, stats_cache_dir=str(tmp_path / "cache"))
    return DataConfig(**{**values, **kwargs})


def test_all_errors_are_data_errors():
    for cls in (DatasetNotFoundError, FeatureSpecError, NonFiniteValueError, ShardReadError, EpisodeFormatError,
                ImageDecodeError, DataConfigError, TokenLengthError):
        assert issubclass(cls, DataError)
    assert issubclass(DatasetNotFoundError, FileNotFoundError) and issubclass(FeatureSpecError, ValueError)


def test_missing_data_dir(tmp_path):
    with pytest.raises(DatasetNotFoundError, match=rf"data directory {tmp_path / 'nowhere'} does not exist"):
        locate_dataset(tmp_path / "nowhere", "libero_goal_no_noops")


def test_missing_dataset_lists_searched_paths_and_found_datasets(good_dir):
    with pytest.raises(DatasetNotFoundError) as error:
        locate_dataset(good_dir, "libero_goal_no_noops")
    message = str(error.value)
    assert str(good_dir / "libero_goal_no_noops") in message
    assert "good_a/1.0.0" in message and "good_b/1.0.0" in message
    with pytest.raises(DatasetNotFoundError, match=r"good_a/2\.0\.0/dataset_info.json"):
        locate_dataset(good_dir, "good_a:2.0.0")


def test_missing_dataset_in_a_mixture_fails_before_reading(good_dir, tmp_path):
    with pytest.raises(DatasetNotFoundError, match="libero_spatial_no_noops"):
        DataPipeline(_config(good_dir, tmp_path, datasets=("libero_4_task_suites",)), process_index=0, process_count=1)


def _edit_features(version_dir, edit):
    path = version_dir / "features.json"
    features = json.loads(path.read_text())
    steps = features["featuresDict"]["features"]["steps"]["sequence"]["feature"]["featuresDict"]["features"]
    edit(steps)
    path.write_text(json.dumps(features))


def test_wrong_feature_shape_names_feature_and_spec(good_dir, tmp_path):
    version_dir = _copy(good_dir, tmp_path)
    _edit_features(version_dir, lambda steps: steps["observation"]["featuresDict"]["features"]["state"]["tensor"]["shape"].update(dimensions=["9"]))
    with pytest.raises(FeatureSpecError) as error:
        read_episodes(locate_dataset(tmp_path, "good_a"))
    assert "'steps/observation/state' is Tensor(shape=(9,), dtype=float32); expected Tensor(shape=(8,), dtype=float32)" in str(error.value)
    assert str(version_dir) in str(error.value)


def test_wrong_feature_dtype(good_dir, tmp_path):
    version_dir = _copy(good_dir, tmp_path)
    _edit_features(version_dir, lambda steps: steps["action"]["tensor"].update(dtype="float64"))
    with pytest.raises(FeatureSpecError, match=r"'steps/action' is Tensor\(shape=\(7,\), dtype=float64\); expected Tensor\(shape=\(7,\), dtype=float32\)"):
        read_episodes(locate_dataset(tmp_path, "good_a"))


def test_missing_feature(good_dir, tmp_path):
    version_dir = _copy(good_dir, tmp_path)
    _edit_features(version_dir, lambda steps: steps["observation"]["featuresDict"]["features"].pop("wrist_image"))
    with pytest.raises(FeatureSpecError, match=r"'steps/observation/wrist_image' is missing; expected Image\(shape=\(None, None, 3\), dtype=uint8\)"):
        read_episodes(locate_dataset(tmp_path, "good_a"))


def test_missing_features_json(good_dir, tmp_path):
    version_dir = _copy(good_dir, tmp_path)
    (version_dir / "features.json").unlink()
    with pytest.raises(FeatureSpecError, match="features.json is missing"):
        read_episodes(locate_dataset(tmp_path, "good_a"))


def test_non_finite_action_names_episode_and_step(tmp_path):
    rng = np.random.default_rng(42)
    episodes = [synthetic_episode(rng, 5, 16, file_path=f"demo_{i}") for i in range(3)]
    action = episodes[2].action.copy()
    action[3, 1] = np.inf
    episodes[2] = Episode(**{**episodes[2].__dict__, "action": action})
    write_dataset(episodes, tmp_path, "nan_data", check_finite=False)
    with pytest.raises(NonFiniteValueError, match=r"dataset nan_data \(.*\), episode 2 \(demo_2\), step 3: action\[1\] = inf"):
        read_episodes(locate_dataset(tmp_path, "nan_data"))


def test_corrupt_shard_names_the_file(good_dir, tmp_path):
    version_dir = _copy(good_dir, tmp_path)
    shard = version_dir / "good_a-train.tfrecord-00001-of-00002"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2: len(data) // 2 + 64] = b"\xff" * 64
    shard.write_bytes(bytes(data))
    with pytest.raises(ShardReadError, match=rf"shard {shard} could not be read"):
        read_episodes(locate_dataset(tmp_path, "good_a"))


def test_truncated_and_missing_shards_name_the_file(good_dir, tmp_path):
    version_dir = _copy(good_dir, tmp_path)
    shard = version_dir / "good_a-train.tfrecord-00000-of-00002"
    shard.write_bytes(shard.read_bytes()[:-100])
    with pytest.raises(ShardReadError, match=str(shard)):
        read_episodes(locate_dataset(tmp_path, "good_a"))
    shard.unlink()
    with pytest.raises(ShardReadError, match=rf"shard {shard} listed in .* does not exist"):
        read_episodes(locate_dataset(tmp_path, "good_a"))


def test_undecodable_image_names_the_sample(good_dir, tmp_path):
    with DataPipeline(_config(good_dir, tmp_path), process_index=0, process_count=1) as pipeline:
        plan = pipeline.sample_plan(0)
        # Simulate a corrupt stored frame (valid TFRecord, bad JPEG payload) at the first sample's row.
        pipeline._images[1][plan.row[0]] = b"\xff\xd8 not really a jpeg"
        with pytest.raises(ImageDecodeError, match=r"dataset good_a .*, episode \d+ .*step \d+, observation/wrist_image: .*not a decodable"):
            pipeline.batch(0)


def test_config_errors(good_dir, tmp_path):
    with pytest.raises(DataConfigError, match=r"unknown data config field\(s\) \['chunk'\]"):
        DataConfig.from_mapping({"data_dir": "x", "chunk": 8})
    with pytest.raises(DataConfigError, match="data.chunk_size must be an integer >= 1"):
        DataConfig(data_dir="x", chunk_size=0)
    with pytest.raises(DataConfigError, match=r"data.opencv_threads must be None or an integer >= 0, got -1"):
        DataConfig(data_dir="x", opencv_threads=-1)
    with pytest.raises(DataConfigError, match="data.weights has 1 entries but data.datasets expands to 2"):
        DataPipeline(_config(good_dir, tmp_path, datasets="good_a,good_b", weights=(1.0,)), process_index=0, process_count=1)
    with pytest.raises(DataConfigError, match="not divisible by the 3 processes"):
        DataPipeline(_config(good_dir, tmp_path), process_index=0, process_count=3)
    with pytest.raises(DataConfigError, match="more than once"):
        DataPipeline(_config(good_dir, tmp_path, datasets=("good_a", "good_a")), process_index=0, process_count=1)
    with pytest.raises(DataError, match="2 episodes cannot be shared by 4 processes"):
        DataPipeline(_config(good_dir, tmp_path, datasets=("good_b",)), process_index=0, process_count=4)


def test_config_from_ml_collections(good_dir):
    import ml_collections

    data = ml_collections.ConfigDict({"data_dir": str(good_dir), "datasets": "good_a,good_b", "batch_size": 8})
    config = DataConfig.from_mapping(data)
    assert config.datasets == ("good_a", "good_b") and config.batch_size == 8 and config.chunk_size == 8


def test_prompt_longer_than_prompt_len(good_dir, tmp_path):
    with pytest.raises(TokenLengthError, match="raise data.prompt_len"):
        DataPipeline(_config(good_dir, tmp_path, prompt_len=8), process_index=0, process_count=1)


def test_statistics_missing_for_a_dataset(good_dir, tmp_path):
    from svla_jax.data.errors import StatisticsError

    config = _config(good_dir, tmp_path)
    with DataPipeline(config, process_index=0, process_count=1) as pipeline:
        statistics = dict(pipeline.statistics)
    with pytest.raises(StatisticsError, match=r"not \['good_b'\]"):
        DataPipeline(dataclasses.replace(config, datasets=("good_a", "good_b")), statistics=statistics,
                     process_index=0, process_count=1)
