"""bench/dispatch_cost.py: one JSON line per argument count, with the jitted call's result checked."""
import json

import pytest

from bench import dispatch_cost


def test_one_line_per_count_with_positive_times(tmp_path, capsys):
    out = tmp_path / "dispatch.jsonl"
    dispatch_cost.main(["--counts", "3,20", "--runs", "5", "--out", str(out)])
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert [line["arrays"] for line in lines] == [3, 20]
    assert all(line["call_us"] >= line["dispatch_us"] > 0 for line in lines)
    assert capsys.readouterr().out.count("dispatch_cost") == 2


@pytest.mark.parametrize("counts", ["x", "0", "3,-1"])
def test_bad_counts_name_the_value(counts):
    with pytest.raises(SystemExit, match="--counts"):
        dispatch_cost.main(["--counts", counts])
