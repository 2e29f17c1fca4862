"""svla_jax.atomic_file: a file is replaced whole when the write completes and left as it was when it fails."""
import pytest

from svla_jax.atomic_file import atomic_path


def test_completed_write_replaces_the_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "sub" / "entry.json"
    with atomic_path(target) as temp:
        assert temp.parent == target.parent and temp != target
        temp.write_text("first")
        assert not target.exists()  # nothing is visible under the name before the block completes
    with atomic_path(target) as temp:
        temp.write_text("second")
    assert target.read_text() == "second"
    assert sorted(p.name for p in target.parent.iterdir()) == ["entry.json"]


def test_failed_write_keeps_the_old_file_and_removes_the_temporary(tmp_path):
    target = tmp_path / "entry.json"
    target.write_text("good")
    with pytest.raises(RuntimeError, match="interrupted"):
        with atomic_path(target) as temp:
            temp.write_text("partial")
            raise RuntimeError("interrupted")
    assert target.read_text() == "good"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["entry.json"]


def test_two_writers_get_their_own_temporaries(tmp_path):
    target = tmp_path / "entry.json"
    with atomic_path(target) as first, atomic_path(target) as second:
        assert first != second
        first.write_text("a")
        second.write_text("b")
    assert target.read_text() == "a"  # the outer block completes last, so its rename wins


def test_the_file_has_the_permissions_of_a_plainly_written_one(tmp_path):
    plain = tmp_path / "plain.json"
    plain.write_text("x")
    with atomic_path(tmp_path / "entry.json") as temp:
        temp.write_text("x")
    assert (tmp_path / "entry.json").stat().st_mode == plain.stat().st_mode
