"""The supervisor's service logs: copied line by line, rotated by size."""

from __future__ import annotations

import io
import os
from pathlib import Path

from services.launcher.cli import rotated
from services.launcher.supervisor import Console, _pump_output, rotate_log


def pump(log_path: Path, lines: list[str], max_bytes: int, backups: int) -> None:
    read_end, write_end = os.pipe()
    with os.fdopen(write_end, "wb") as child_output:  # a few kB: fits the pipe's buffer
        child_output.write("".join(f"{line}\n" for line in lines).encode())
    _pump_output(os.fdopen(read_end, "rb"), str(log_path), "svc", Console(io.StringIO(), None),
                 max_bytes=max_bytes, backups=backups)


def test_a_service_log_is_rotated_before_it_passes_its_size_and_keeps_its_backups(tmp_path):
    log_path = tmp_path / "svc.log"
    log_path.write_text("x" * 50 + "\n")  # an earlier run's output
    lines = [f"line {i:03d}" for i in range(200)]
    pump(log_path, lines, max_bytes=1000, backups=2)
    files = [Path(f"{log_path}.2"), Path(f"{log_path}.1"), log_path]  # oldest first
    assert all(f.is_file() for f in files) and not Path(f"{log_path}.3").exists()
    assert all(0 < f.stat().st_size <= 1000 for f in files)
    kept = [line.split(" ", 1)[1] for f in files for line in f.read_text().splitlines()]
    # the newest lines, in order, none lost between the files; the oldest dropped
    assert len(kept) > 50 and kept == lines[-len(kept):]


def test_rotating_without_backups_starts_the_log_afresh(tmp_path):
    log_path = tmp_path / "svc.log"
    log_path.write_text("old\n")
    rotate_log(str(log_path), backups=0)
    assert list(tmp_path.iterdir()) == []


def test_a_follower_of_the_log_sees_the_rotation(tmp_path):
    log_path = tmp_path / "svc.log"
    log_path.write_text("before\n")
    with open(log_path) as followed:
        assert not rotated(followed, log_path)
        rotate_log(str(log_path), backups=1)
        assert not rotated(followed, log_path)  # renamed, the new file not begun yet
        log_path.write_text("after\n")
        assert rotated(followed, log_path)
