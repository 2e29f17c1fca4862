"""The benchmarks' output: each record printed as one JSON line as soon as it is measured, and appended
to the --out file, so a run cut off by its time limit keeps every line it had."""
from __future__ import annotations

import json


def emit(record: dict, out: str | None) -> None:
    line = json.dumps(record)
    print(line, flush=True)
    if out:
        with open(out, "a") as lines:
            lines.write(line + "\n")
