"""eval.main's resume guard: finished rows are reused only under the settings they were made with."""
import argparse
import json

import pytest

from eval import main as eval_main
from eval.policy_loading import checkpoint_source


def _step(root, step):
    for part in ("params", "assets"):
        (root / "checkpoints" / str(step) / part).mkdir(parents=True)


def test_a_workdir_resolves_to_its_latest_step(tmp_path):
    _step(tmp_path, 2)
    assert checkpoint_source(tmp_path) == str(tmp_path / "checkpoints" / "2")
    _step(tmp_path, 10)  # training went on
    assert checkpoint_source(tmp_path) == str(tmp_path / "checkpoints" / "10")
    assert checkpoint_source(tmp_path / "checkpoints" / "2") == str(tmp_path / "checkpoints" / "2")
    assert checkpoint_source(tmp_path / "missing") == str(tmp_path / "missing")


def _settings(checkpoint, **changes):
    args = eval_main.parse(["--checkpoint", str(checkpoint)])[0]
    return eval_main._run_settings(argparse.Namespace(**{**vars(args), **changes}), [])


def test_rows_of_other_settings_are_refused_naming_each_difference(tmp_path, capsys):
    _step(tmp_path, 2)
    rows = [{"suite": "spatial", "task_id": 0, "settings": _settings(tmp_path)}]
    eval_main._check_resumable(tmp_path, rows, _settings(tmp_path))  # the same run: resumes
    _step(tmp_path, 4)
    with pytest.raises(ValueError) as error:
        eval_main._check_resumable(tmp_path, rows, _settings(tmp_path, image_size=128))
    message = str(error.value)
    assert f"checkpoint: {str(tmp_path / 'checkpoints' / '2')!r} there, {str(tmp_path / 'checkpoints' / '4')!r} now" \
        in message
    assert "image_size: 256 there, 128 now" in message and "another --out" in message
    json.dumps(rows)  # the settings are plain JSON, as results.jsonl stores them
    # rows written before settings were recorded are kept, with a warning
    eval_main._check_resumable(tmp_path, [{"suite": "spatial", "task_id": 1}], _settings(tmp_path))
    assert "predate recorded settings" in capsys.readouterr().err
