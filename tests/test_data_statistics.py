"""Statistics against NumPy, the fingerprint-keyed cache, save / load, and the stats CLI."""
import json

import numpy as np
import pytest

from svla_jax.data import rlds, statistics
from svla_jax.data.errors import StatisticsError
from svla_jax.data.rlds import locate_dataset
from svla_jax.data.stats import main as stats_main
from svla_jax.data.synthetic import synthetic_episodes
from svla_jax.data.write import write_dataset


def _write(root, name, seed, count):
    episodes = list(synthetic_episodes(seed=seed, num_episodes=count, steps=(4, 12), image_size=16))
    write_dataset(episodes, root, name, episodes_per_shard=3)
    return episodes


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("stats_data")
    return root, {"alpha": _write(root, "alpha", 10, 5), "beta": _write(root, "beta", 11, 4)}


def _numpy_summary(x):
    x = x.astype(np.float64)
    return {"mean": x.mean(0), "std": x.std(0), "min": x.min(0), "max": x.max(0),
            "q01": np.quantile(x, 0.01, axis=0), "q99": np.quantile(x, 0.99, axis=0)}


def test_statistics_match_numpy(datasets, tmp_path):
    root, written = datasets
    summary = statistics.dataset_statistics(locate_dataset(root, "alpha"), cache_dir=tmp_path)
    actions = np.concatenate([e.action for e in written["alpha"]])
    states = np.concatenate([e.state for e in written["alpha"]])
    assert summary["episodes"] == 5 and summary["steps"] == len(actions)
    assert summary["instructions"] == sorted({e.instruction for e in written["alpha"]})
    for key, values in (("action", actions), ("state", states)):
        for field, expected in _numpy_summary(values).items():
            np.testing.assert_allclose(summary["raw"][key][field], expected, rtol=1e-6, atol=1e-7, err_msg=f"{key}/{field}")

    normalization = summary["normalization"]
    transformed = actions.copy()
    transformed[:, -1] = 1.0 - np.clip(actions[:, -1], 0.0, 1.0)
    for field, expected in _numpy_summary(transformed).items():
        np.testing.assert_allclose(normalization["action"][field], expected, rtol=1e-6, atol=1e-7)
    assert normalization["action"]["mask"] == [True] * 6 + [False]
    np.testing.assert_allclose(normalization["proprio"]["q99"], np.quantile(states.astype(np.float64), 0.99, axis=0), rtol=1e-6)
    assert normalization["num_transitions"] == len(actions) and normalization["num_trajectories"] == 5
    # The gripper column really was transformed: LIBERO's -1 / +1 become 1 / 0.
    assert set(np.unique(transformed[:, -1])) <= {0.0, 1.0} and normalization["action"]["min"][-1] == 0.0


def test_cache_is_used_and_keyed_by_dataset_files(tmp_path, monkeypatch):
    data, cache = tmp_path / "data", tmp_path / "cache"
    _write(data, "gamma", 20, 3)
    location = locate_dataset(data, "gamma")
    first = statistics.dataset_statistics(location, cache_dir=cache)
    cached_files = list(cache.glob("gamma-1.0.0-*.json"))
    assert len(cached_files) == 1 and first["fingerprint"][:16] in cached_files[0].name

    def no_reading(*args, **kwargs):
        raise AssertionError("statistics were recomputed although they are cached")

    monkeypatch.setattr(rlds, "read_episodes", no_reading)
    assert statistics.dataset_statistics(location, cache_dir=cache) == first
    monkeypatch.undo()

    write_dataset(list(synthetic_episodes(seed=21, num_episodes=3, steps=(4, 12), image_size=16)), data, "gamma", overwrite=True)
    second = statistics.dataset_statistics(location, cache_dir=cache)
    assert second["fingerprint"] != first["fingerprint"]
    assert second["raw"]["action"]["mean"] != first["raw"]["action"]["mean"]
    assert len(list(cache.glob("gamma-1.0.0-*.json"))) == 2


def test_save_and_load_in_openvla_format(datasets, tmp_path):
    root, _ = datasets
    entries = {
        name: statistics.dataset_statistics(locate_dataset(root, name), cache_dir=tmp_path / "cache")["normalization"]
        for name in ("alpha", "beta")
    }
    path = statistics.save_statistics(entries, tmp_path / "checkpoint")
    assert path.name == "dataset_statistics.json"
    on_disk = json.loads(path.read_text())
    assert set(on_disk) == {"alpha", "beta"}
    assert set(on_disk["alpha"]) == {"action", "proprio", "num_transitions", "num_trajectories"}
    assert set(on_disk["alpha"]["action"]) == {"mean", "std", "max", "min", "q01", "q99", "mask"}
    assert statistics.load_statistics(tmp_path / "checkpoint") == entries


def test_load_statistics_errors(tmp_path):
    with pytest.raises(StatisticsError, match="dataset_statistics.json does not exist"):
        statistics.load_statistics(tmp_path)
    (tmp_path / "dataset_statistics.json").write_text("{not json")
    with pytest.raises(StatisticsError, match="not valid JSON"):
        statistics.load_statistics(tmp_path)
    (tmp_path / "dataset_statistics.json").write_text(json.dumps({"x": {"action": {"q01": [0.0] * 7}}}))
    with pytest.raises(StatisticsError, match="'action/mean' should be 7 numbers"):
        statistics.load_statistics(tmp_path)


def test_stats_cli_prints_raw_statistics_per_dataset(datasets, tmp_path, capsys):
    root, written = datasets
    assert stats_main(["--data-dir", str(root), "--datasets", "alpha,beta", "--cache-dir", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2
    for line, name in zip(lines, ("alpha", "beta")):
        record = json.loads(line)
        episodes = written[name]
        assert record["dataset"] == name
        assert record["episodes"] == len(episodes) and record["steps"] == sum(len(e.action) for e in episodes)
        assert set(record["action"]) == {"q01", "q99", "mean", "std"}
        raw_actions = np.concatenate([e.action for e in episodes])  # the stored gripper: -1 / +1
        np.testing.assert_allclose(record["action"]["mean"], raw_actions.astype(np.float64).mean(0), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(record["state"]["q01"], np.quantile(np.concatenate([e.state for e in episodes]).astype(np.float64), 0.01, axis=0), rtol=1e-6)


def test_stats_cli_reports_missing_dataset(datasets, tmp_path, capsys):
    root, _ = datasets
    assert stats_main(["--data-dir", str(root), "--datasets", "alpha,nope", "--cache-dir", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "nope" in err and "alpha/1.0.0" in err and "beta/1.0.0" in err
