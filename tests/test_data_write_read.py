"""Writer -> reader round trips, through our reader and through tfds itself; host sharding of episodes."""
import json

import numpy as np
import pytest

from svla_jax.data.errors import EpisodeFormatError, NonFiniteValueError
from svla_jax.data.image_transforms import decode_image
from svla_jax.data.rlds import locate_dataset, read_episodes
from svla_jax.data.synthetic import synthetic_episode, synthetic_episodes
from svla_jax.data.write import Episode, load_npz_episode, main as write_main, write_dataset

import tensorflow_datasets as tfds


@pytest.fixture(scope="module")
def episodes():
    return list(synthetic_episodes(seed=1, num_episodes=7, steps=(3, 9), image_size=32))


@pytest.fixture(scope="module")
def png_dataset(tmp_path_factory, episodes):
    root = tmp_path_factory.mktemp("png")
    write_dataset(episodes, root, "toy_png", episodes_per_shard=2, encoding_format="png")
    return root


def test_round_trip_is_exact_with_png(png_dataset, episodes):
    location = locate_dataset(png_dataset, "toy_png")
    assert (location.name, location.version) == ("toy_png", "1.0.0")
    table = read_episodes(location)
    assert table.num_episodes == len(episodes)
    np.testing.assert_array_equal(table.episode_lengths, [len(e.action) for e in episodes])
    np.testing.assert_array_equal(table.episode_indices, np.arange(len(episodes)))
    np.testing.assert_array_equal(table.actions, np.concatenate([e.action for e in episodes]))
    np.testing.assert_array_equal(table.states, np.concatenate([e.state for e in episodes]))
    assert table.episode_paths == tuple(e.file_path for e in episodes)
    rows = iter(range(table.num_steps))
    for episode in episodes:
        for t in range(len(episode.action)):
            row = next(rows)
            np.testing.assert_array_equal(decode_image(table.images[row]), episode.image[t])
            np.testing.assert_array_equal(decode_image(table.wrist_images[row]), episode.wrist_image[t])
            assert table.instructions[table.instruction_ids[row]] == episode.instruction


def test_layout_is_tfds_rlds_and_tfds_reads_it(png_dataset, episodes):
    version_dir = png_dataset / "toy_png" / "1.0.0"
    names = sorted(p.name for p in version_dir.iterdir())
    assert names == ["dataset_info.json", "features.json"] + [
        f"toy_png-train.tfrecord-{i:05d}-of-00004" for i in range(4)
    ]
    info = json.loads((version_dir / "dataset_info.json").read_text())
    assert [int(n) for n in info["splits"][0]["shardLengths"]] == [2, 2, 2, 1]

    builder = tfds.builder_from_directory(str(version_dir))
    assert builder.info.splits["train"].num_examples == len(episodes)
    for episode, stored in zip(episodes, builder.as_dataset(split="train", shuffle_files=False)):
        steps = list(stored["steps"].as_numpy_iterator())
        assert len(steps) == len(episode.action)
        for t, step in enumerate(steps):
            np.testing.assert_array_equal(step["observation"]["image"], episode.image[t])
            np.testing.assert_array_equal(step["observation"]["state"], episode.state[t])
            np.testing.assert_array_equal(step["observation"]["joint_state"], episode.joint_state[t])
            np.testing.assert_array_equal(step["action"], episode.action[t])
            assert step["language_instruction"].decode() == episode.instruction
            assert step["is_first"] == (t == 0) and step["is_last"] == (t == len(steps) - 1)
            assert step["reward"] == float(t == len(steps) - 1) and step["discount"] == 1.0
        assert stored["episode_metadata"]["file_path"].numpy().decode() == episode.file_path


def test_jpeg_round_trip_is_close_and_rgb(tmp_path):
    rng = np.random.default_rng(0)
    episode = synthetic_episode(rng, 4, image_size=48)
    red = np.zeros_like(episode.image)
    red[..., 0] = 255  # a channel-order mix-up would turn this blue
    episode = Episode(**{**episode.__dict__, "image": red})
    write_dataset([episode], tmp_path, "toy_jpeg")
    table = read_episodes(locate_dataset(tmp_path, "toy_jpeg"))
    assert table.image_shape == (48, 48, 3)
    decoded = np.stack([decode_image(b) for b in table.wrist_images]).astype(int)
    assert np.abs(decoded - episode.wrist_image).mean() < 6.0  # JPEG q95 on small, noisy frames
    red_decoded = decode_image(table.images[0]).astype(int)
    assert red_decoded[..., 0].min() > 240 and red_decoded[..., 1:].max() < 15
    # OpenCV decodes exactly like TensorFlow's accurate integer IDCT (TF's default, INTEGER_FAST, is
    # about 1 level off on average: OpenVLA's pipeline uses that one).
    from svla_jax.data.tensorflow_cpu import tf

    for stored, ours in zip(table.wrist_images, decoded):
        reference = tf.io.decode_jpeg(stored, dct_method="INTEGER_ACCURATE").numpy()
        np.testing.assert_array_equal(reference, ours)


def test_processes_read_disjoint_shards_covering_all_episodes(png_dataset):
    location = locate_dataset(png_dataset, "toy_png")
    full = read_episodes(location, with_images=False)
    parts = [read_episodes(location, process_index=p, process_count=3, with_images=False) for p in range(3)]
    indices = np.concatenate([p.episode_indices for p in parts])
    np.testing.assert_array_equal(np.sort(indices), np.arange(full.num_episodes))
    assert all(p.num_episodes >= 2 for p in parts)
    np.testing.assert_array_equal(np.concatenate([p.actions for p in parts]), full.actions)
    assert all(p.images is None for p in parts)


def test_newest_version_is_chosen_unless_pinned(tmp_path):
    rng = np.random.default_rng(3)
    write_dataset([synthetic_episode(rng, 2, 16)], tmp_path, "toy", version="1.0.0")
    write_dataset([synthetic_episode(rng, 3, 16)], tmp_path, "toy", version="1.2.0")
    assert locate_dataset(tmp_path, "toy").version == "1.2.0"
    assert read_episodes(locate_dataset(tmp_path, "toy:1.0.0")).num_steps == 2
    with pytest.raises(FileExistsError, match="overwrite"):
        write_dataset([synthetic_episode(rng, 2, 16)], tmp_path, "toy", version="1.0.0")
    write_dataset([synthetic_episode(rng, 5, 16)], tmp_path, "toy", version="1.0.0", overwrite=True)
    assert read_episodes(locate_dataset(tmp_path, "toy:1.0.0")).num_steps == 5


def test_writer_cli_from_npz(tmp_path, capsys):
    rng = np.random.default_rng(4)
    source = tmp_path / "npz"
    source.mkdir()
    written = []
    for i in range(3):
        e = synthetic_episode(rng, 3 + i, 16, file_path=f"demo_{i}")
        np.savez(source / f"ep{i:03d}.npz", image=e.image, wrist_image=e.wrist_image, state=e.state,
                 joint_state=e.joint_state, action=e.action, instruction=e.instruction, file_path=e.file_path)
        written.append(e)
    assert write_main(["--episodes", str(source), "--data-dir", str(tmp_path / "out"), "--name", "cli_toy"]) == 0
    assert "wrote 3 episodes" in capsys.readouterr().out
    table = read_episodes(locate_dataset(tmp_path / "out", "cli_toy"))
    np.testing.assert_array_equal(table.actions, np.concatenate([e.action for e in written]))
    assert table.episode_paths == ("demo_0", "demo_1", "demo_2")
    assert load_npz_episode(source / "ep000.npz").instruction == written[0].instruction


def test_writer_rejects_bad_episodes_by_name(tmp_path):
    rng = np.random.default_rng(5)
    good = synthetic_episode(rng, 4, 16)
    short_state = Episode(**{**good.__dict__, "state": good.state[:3]})
    with pytest.raises(EpisodeFormatError, match=r"episode 1: state has shape \(3, 8\); expected \[4, 8\]"):
        write_dataset([good, short_state], tmp_path, "bad")
    nan_action = good.action.copy()
    nan_action[2, 5] = np.nan
    with pytest.raises(NonFiniteValueError, match=r"episode 0: action\[2, 5\] = nan at step 2"):
        write_dataset([Episode(**{**good.__dict__, "action": nan_action})], tmp_path, "bad")
    with pytest.raises(EpisodeFormatError, match="dtype float64"):
        write_dataset([Episode(**{**good.__dict__, "state": good.state.astype(np.float64)})], tmp_path, "bad")
    assert not (tmp_path / "bad" / "1.0.0").exists()  # nothing half-written is left behind


def test_episode_metadata_and_merged_parts(tmp_path):
    """Integer episode metadata round-trips; merge_datasets joins parts in order, renumbering their shards."""
    import dataclasses

    from svla_jax.data.write import merge_datasets

    episodes = [dataclasses.replace(e, metadata={"task_index": i // 2, "init_state_index": i})
                for i, e in enumerate(synthetic_episodes(seed=7, num_episodes=5, steps=(3, 6), image_size=16))]
    first = write_dataset(episodes[:2], tmp_path / "parts" / "a", "part")
    second = write_dataset(episodes[2:], tmp_path / "parts" / "b", "part", episodes_per_shard=2)
    merged = merge_datasets([first, second], tmp_path, "joined")
    assert not first.exists() and not second.exists()
    assert sorted(p.name for p in merged.glob("*.tfrecord-*")) == [f"joined-train.tfrecord-{i:05d}-of-00003"
                                                                   for i in range(3)]
    table = read_episodes(locate_dataset(tmp_path, "joined"))
    np.testing.assert_array_equal(table.episode_metadata["task_index"], [0, 0, 1, 1, 2])
    np.testing.assert_array_equal(table.episode_metadata["init_state_index"], np.arange(5))
    np.testing.assert_array_equal(table.actions, np.concatenate([e.action for e in episodes]))
    with pytest.raises(EpisodeFormatError, match="metadata keys"):
        write_dataset([episodes[0], dataclasses.replace(episodes[1], metadata=None)], tmp_path, "mixed")
