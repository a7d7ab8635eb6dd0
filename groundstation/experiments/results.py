"""Results files shared by the studies: a resumable CSV written row by row, and the commit."""

from __future__ import annotations

import csv
import os
import subprocess
from collections.abc import Iterable, Sequence
from pathlib import Path

__all__ = ["append_rows", "git_commit", "read_rows"]


def git_commit() -> str:
    """The repository's short commit, or ``"unknown"`` outside a git checkout."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short=12", "HEAD"],
            cwd=Path(__file__).resolve().parents[2],  # the checkout, if this is one
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def read_rows(csv_path: Path, columns: Sequence[str]) -> list[dict]:
    """Rows of a (possibly interrupted) CSV; a torn last line is ignored."""
    if not csv_path.exists():
        return []
    rows = []
    with csv_path.open(newline="") as fh:
        for row in csv.DictReader(fh):
            if None in row or any(row.get(c) in (None, "") for c in columns):
                continue  # a line cut by an interrupted write
            rows.append(row)
    return rows


def append_rows(
    csv_path: Path,
    results: Iterable[dict],
    columns: Sequence[str],
    *,
    total: int,
    skipped: int,
    progress: bool,
    unit: str = "flight",
) -> None:
    """Append each result as it comes (flushed and fsynced), with a progress bar and ETA."""
    from tqdm import tqdm

    if csv_path.exists():
        # An interrupted run may have left half a line: cut it off before appending.
        data = csv_path.read_bytes()
        if data and not data.endswith(b"\n"):
            csv_path.write_bytes(data[: data.rfind(b"\n") + 1])
    new_file = not csv_path.exists() or csv_path.stat().st_size == 0
    with csv_path.open("a", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(columns))
        if new_file:
            writer.writeheader()
        bar = tqdm(
            total=total, desc=f"{unit}s ({skipped} already done)", disable=not progress, unit=unit
        )
        for row in results:
            writer.writerow(row)
            fh.flush()
            os.fsync(fh.fileno())
            bar.update(1)
        bar.close()
