"""DataPipeline: batch layout and content, determinism, resumption, mixtures, process shards."""
import dataclasses

import numpy as np
import pytest

from svla_jax.data import image_transforms as it
from svla_jax.data.config import DataConfig
from svla_jax.data.gripper import gripper_to_open_fraction
from svla_jax.data.normalization import Bounds, normalize
from svla_jax.data.pipeline import DataPipeline
from svla_jax.data.synthetic import synthetic_episodes
from svla_jax.data.tokenization import openvla_prompt
from svla_jax.data.write import write_dataset

K = 4


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipeline_data")
    # Short episodes (3..6 steps) with K = 4: many chunks reach past an episode's end.
    write_dataset(synthetic_episodes(seed=30, num_episodes=6, steps=(3, 6), image_size=40), root, "suite_a", episodes_per_shard=2)
    write_dataset(synthetic_episodes(seed=31, num_episodes=4, steps=(8, 12), image_size=40), root, "suite_b", episodes_per_shard=2)
    return root


@pytest.fixture(scope="module")
def config(data_dir, tmp_path_factory):
    return DataConfig(
        data_dir=str(data_dir), datasets=("suite_a", "suite_b"), image_size=32, chunk_size=K, prompt_len=40,
        text_len=24, batch_size=16, augment=True, seed=7, num_workers=2, prefetch=2,
        stats_cache_dir=str(tmp_path_factory.mktemp("stats_cache")),
    )


@pytest.fixture(scope="module")
def pipeline(config):
    with DataPipeline(config, process_index=0, process_count=1) as p:
        yield p


def _assert_batches_equal(a, b):
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_batch_layout(pipeline):
    batch = pipeline.batch(0)
    expected = {
        "images": ((16, 2, 32, 32, 3), np.uint8),
        "proprio": ((16, 8), np.float32),
        "prompt_tokens": ((16, 40), np.int32),
        "prompt_mask": ((16, 40), np.bool_),
        "text_tokens": ((16, 24), np.int32),
        "text_mask": ((16, 24), np.bool_),
        "actions": ((16, K, 7), np.float32),
    }
    assert {k: (v.shape, v.dtype) for k, v in batch.items()} == expected
    assert np.all(np.abs(batch["actions"][..., :6]) <= 1) and np.all(np.abs(batch["proprio"]) <= 1)
    assert set(np.unique(batch["actions"][..., 6])) <= {0.0, 1.0}  # gripper open fraction, not normalised


def test_batch_content_matches_the_stored_steps(pipeline):
    for step in range(6):
        batch, plan = pipeline.batch(step), pipeline.sample_plan(step)
        for i in range(16):
            table = pipeline.tables[plan.dataset[i]]
            stats = pipeline.statistics[table.location.name]
            row = int(plan.row[i])
            episode = int(np.searchsorted(table.episode_starts, row, side="right") - 1)
            last = int(table.episode_starts[episode] + table.episode_lengths[episode] - 1)
            chunk = [min(row + k, last) for k in range(K)]
            expected_actions = normalize(gripper_to_open_fraction(table.actions[chunk]), Bounds.from_statistics(stats["action"]))
            np.testing.assert_array_equal(batch["actions"][i], expected_actions)
            np.testing.assert_array_equal(
                batch["proprio"][i], normalize(table.states[row], Bounds.from_statistics(stats["proprio"]))
            )
            instruction = table.instructions[table.instruction_ids[row]]
            prompt = batch["prompt_tokens"][i][batch["prompt_mask"][i]].tolist()
            assert prompt == pipeline.tokenizers.llm(openvla_prompt(instruction), add_special_tokens=False)["input_ids"]
            text = batch["text_tokens"][i][batch["text_mask"][i]].tolist()
            assert text == pipeline.tokenizers.text(instruction)["input_ids"]


def test_chunks_reach_past_episode_ends_and_are_padded(pipeline):
    padded = 0
    for step in range(10):
        plan, batch = pipeline.sample_plan(step), pipeline.batch(step)
        for i in range(16):
            table = pipeline.tables[plan.dataset[i]]
            row = int(plan.row[i])
            episode = int(np.searchsorted(table.episode_starts, row, side="right") - 1)
            remaining = int(table.episode_starts[episode] + table.episode_lengths[episode]) - row
            if remaining < K:
                padded += 1
                for k in range(remaining, K):  # repeated last action of the episode
                    np.testing.assert_array_equal(batch["actions"][i, k], batch["actions"][i, remaining - 1])
    assert padded > 10


def test_same_seed_agrees_and_other_seeds_differ(pipeline, config):
    first, second = pipeline.iterator(), pipeline.iterator()
    other = DataPipeline(dataclasses.replace(config, seed=8), process_index=0, process_count=1)
    for _ in range(3):
        a, b, c = next(first), next(second), next(other.iterator(start_step=first.step - 1))
        _assert_batches_equal(a, b)
        assert not np.array_equal(a["images"], c["images"]) and not np.array_equal(a["actions"], c["actions"])
    other.close()


def test_resumed_iterator_equals_the_uninterrupted_one(pipeline, config):
    uninterrupted = pipeline.iterator(start_step=0)
    batches = [next(uninterrupted) for _ in range(8)]
    uninterrupted.close()
    with DataPipeline(config, process_index=0, process_count=1) as restarted:  # as after a restart
        resumed = restarted.iterator(start_step=5)
        assert resumed.step == 5
        for expected in batches[5:]:
            _assert_batches_equal(next(resumed), expected)
        assert resumed.step == 8
    assert not np.array_equal(batches[5]["images"], batches[6]["images"])


def test_worker_count_does_not_change_batches(pipeline, config):
    with DataPipeline(dataclasses.replace(config, num_workers=1, prefetch=1), process_index=0, process_count=1) as single:
        for step in (0, 3):
            _assert_batches_equal(single.batch(step), pipeline.batch(step))


def test_without_augmentation_images_are_plain_resizes(config):
    with DataPipeline(dataclasses.replace(config, augment=False), process_index=0, process_count=1) as plain:
        batch, plan = plain.batch(2), plain.sample_plan(2)
        for i in range(16):
            table = plain.tables[plan.dataset[i]]
            for v, column in enumerate((table.images, table.wrist_images)):
                expected = it.resize_image(it.decode_image(column[plan.row[i]]), 32)
                np.testing.assert_array_equal(batch["images"][i, v], expected)


def test_mixture_weights_are_honoured(config):
    with DataPipeline(dataclasses.replace(config, weights=(0.8, 0.2), augment=False), process_index=0, process_count=1) as p:
        np.testing.assert_allclose(p.probabilities, [0.8, 0.2])
        drawn = np.concatenate([p.sample_plan(step).dataset for step in range(200)])  # 3200 samples
        assert abs(np.mean(drawn == 0) - 0.8) < 0.03
    with DataPipeline(dataclasses.replace(config, augment=False), process_index=0, process_count=1) as p:
        steps = np.array([t.num_steps for t in p.tables], float)
        np.testing.assert_allclose(p.probabilities, steps / steps.sum())  # default: every stored step alike
        drawn = np.concatenate([p.sample_plan(step).dataset for step in range(200)])
        assert abs(np.mean(drawn == 0) - steps[0] / steps.sum()) < 0.03
        rows_a = np.concatenate([p.sample_plan(s).row[p.sample_plan(s).dataset == 0] for s in range(200)])
        assert len(np.unique(rows_a)) == p.tables[0].num_steps  # every step of a dataset gets drawn


def test_saved_statistics_and_tokenizers_reproduce_the_batches(pipeline, config, tmp_path):
    pipeline.save(tmp_path)
    assert (tmp_path / "dataset_statistics.json").is_file() and (tmp_path / "text_tokenizer").is_dir()
    with DataPipeline.from_saved(config, tmp_path, process_index=0, process_count=1) as restored:
        _assert_batches_equal(restored.batch(4), pipeline.batch(4))


def test_processes_sample_their_own_shards(config):
    shards = [DataPipeline(config, process_index=p, process_count=2) for p in range(2)]
    assert [s.local_batch_size for s in shards] == [8, 8]
    for d in range(2):
        episodes = [set(s.tables[d].episode_indices.tolist()) for s in shards]
        assert not episodes[0] & episodes[1] and len(episodes[0] | episodes[1]) == (6, 4)[d]
    for s in shards:
        assert s.statistics == shards[0].statistics  # whole-dataset statistics on every process
        assert s.tokenizers.llm.get_vocab() == shards[0].tokenizers.llm.get_vocab()
        assert s.batch(0)["images"].shape == (8, 2, 32, 32, 3)
    assert not np.array_equal(shards[0].batch(0)["proprio"], shards[1].batch(0)["proprio"])
    for s in shards:
        s.close()


def test_tokenizers_from_local_directories_and_pinned_versions(pipeline, config, tmp_path):
    from svla_jax.data.tokenization import save_tokenizers

    save_tokenizers(pipeline.tokenizers, tmp_path)
    configured = dataclasses.replace(
        config, datasets=("suite_a:1.0.0", "suite_b"), llm_tokenizer_dir=str(tmp_path / "llm_tokenizer"),
        text_tokenizer_dir=str(tmp_path / "text_tokenizer"),
    )
    with DataPipeline(configured, process_index=0, process_count=1) as from_dirs:
        assert from_dirs.dataset_names == ("suite_a", "suite_b")
        assert from_dirs.tokenizers.llm.name_or_path == str(tmp_path / "llm_tokenizer")  # loaded, not built
        _assert_batches_equal(from_dirs.batch(1), pipeline.batch(1))
