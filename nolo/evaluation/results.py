"""The results store: one JSONL file of episode records, appended to by every worker,
read back whole after a kill, and the key that makes a rerun skip what is already there.

Each finished episode is appended as one whole line (a single O_APPEND write), so a killed
run loses at most the episodes in progress, and a torn last line is cut before the next
append. A record is identified by (method, seed, protocol, success mode, step budget,
episode): a rerun skips every key already in the file.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from nolo.fileio import to_jsonable


def result_key(rec: dict) -> tuple:
    return (rec["method"], int(rec["seed"]), rec["protocol"], rec["success_mode"], int(rec["max_steps"]), rec["episode_id"])


def read_results(path: str | os.PathLike) -> list[dict]:
    """Every whole line of a results file; a torn last line (a killed writer) is ignored."""
    path = Path(path)
    if not path.is_file():
        return []
    out = []
    with path.open("rb") as f:
        lines = f.read().split(b"\n")
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines) - 1:  # no newline after it: it was being written when the run died
                continue
            raise ValueError(f"damaged line {i + 1} in results file {path}") from None
    return out


def repair_results(path: Path) -> None:
    """Cut a torn last line so the next append starts on a line of its own."""
    if not path.is_file() or path.stat().st_size == 0:
        return
    with path.open("rb+") as f:
        f.seek(-1, os.SEEK_END)
        if f.read(1) == b"\n":
            return
        f.seek(0)
        data = f.read()
        f.truncate(data.rfind(b"\n") + 1)


def append_result(path: str | os.PathLike, rec: dict) -> None:
    """Append one record as a whole line in a single write (O_APPEND: lines never interleave)."""
    line = (json.dumps(rec, separators=(",", ":"), default=to_jsonable) + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, line)
    finally:
        os.close(fd)
