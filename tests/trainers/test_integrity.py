"""Every checkpoint is verified on load: flipped bytes are caught, and the previous good checkpoint is used."""

from __future__ import annotations

import shutil
import struct
import zipfile
from pathlib import Path

import pytest
import torch

import td3_rl.trainers.checkpoint as ck
from td3_rl.cli import main

ARGS = ["--task", "Pendulum-v1", "--init-random-steps", "100", "--frames-per-batch", "50", "--hidden-sizes", "16"]
ARGS += ["16", "--batch-size", "16", "--buffer-size", "500", "--eval-every", "0", "--eval-episodes", "1"]
ARGS += ["--checkpoint-every", "100", "--save-buffer", "--threads", "1", "--no-progress"]


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("integrity") / "run"
    threads = torch.get_num_threads()
    assert main(["train", *ARGS, "--total-steps", "200", "--run-dir", str(run_dir)]) == 0
    torch.set_num_threads(threads)
    return run_dir


def _flip(path: Path, count: int = 64) -> None:
    """Flip ``count`` bytes in the middle of the checkpoint's largest tensor (an uncompressed zip entry)."""
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as archive:
        entry = max((i for i in archive.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    assert entry.compress_type == zipfile.ZIP_STORED and entry.file_size > 2 * count
    # The local header: 30 fixed bytes, then the name and an extra field whose lengths it gives.
    name_len, extra_len = struct.unpack_from("<HH", data, entry.header_offset + 26)
    start = entry.header_offset + 30 + name_len + extra_len + (entry.file_size - count) // 2
    for i in range(start, start + count):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


def test_flipped_bytes_pass_torch_load_but_not_the_crc_check(tmp_path, saved):
    run_dir = tmp_path / "run"
    shutil.copytree(saved, run_dir)
    newest = ck.list_checkpoints(run_dir)[-1]
    _flip(newest)
    torch.load(newest, weights_only=True)  # what the reliability trial resumed from, silently
    with pytest.raises(ck.CheckpointError, match=r"step_000000200\.pt is truncated or corrupt \(its entry .* fails"):
        ck.load_checkpoint(newest)
    with pytest.warns(ck.CheckpointWarning, match=r"using step_000000100\.pt instead"):
        assert ck.load_latest(run_dir)["step"] == 100
    with pytest.raises(ck.CheckpointError):
        ck.load_latest(run_dir, fallback=False)


def test_a_resume_says_so_in_one_line_and_continues_from_the_previous_checkpoint(tmp_path, saved, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(saved, run_dir)
    _flip(ck.list_checkpoints(run_dir)[-1])
    assert main(["train", "--run-dir", str(run_dir), "--resume", "--total-steps", "250", "--threads", "1"]) == 0
    err = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(err) == 1 and "step_000000200.pt is truncated or corrupt" in err[0] and "step_000000100.pt" in err[0]
    assert ck.load_latest(run_dir)["step"] == 250


def test_every_checkpoint_damaged_is_one_error(tmp_path, saved, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(saved, run_dir)
    for path in ck.list_checkpoints(run_dir):
        _flip(path)
    before = {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file()}
    assert main(["train", "--run-dir", str(run_dir), "--resume", "--total-steps", "300"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "all 2 checkpoints of" in err[0] and "are damaged or foreign" in err[0]
    assert {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file()} == before
