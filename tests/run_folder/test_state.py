"""A run folder is never bricked; what a run writes is written atomically; stale temporary files go."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
import torch
from tiny_runs import config_factory, restore_threads_fixture, tiny_pendulum

import td3_rl.trainers.checkpoint as ck
from td3_rl.run_folder import atomic
from td3_rl.run_folder.csv_rows import truncate_csv
from td3_rl.run_folder.state import RunFolderError, check_writable_folder, folder_state
from td3_rl.trainers.config import TD3Config
from td3_rl.trainers.training import train

BASE = tiny_pendulum(
    total_steps=200,
    hidden_sizes=(16, 16),
    batch_size=16,
    buffer_size=500,
    eval_every=100,
    checkpoint_every=100,
    save_buffer=True,
)
_cfg = config_factory(BASE)
_restore_threads = restore_threads_fixture()


@pytest.fixture(scope="module")
def fresh(tmp_path_factory) -> Path:
    """What a first start of BASE leaves."""
    run_dir = tmp_path_factory.mktemp("fresh")
    train(_cfg(run_dir))
    return run_dir


def _killed_before_its_first_checkpoint(run_dir: Path) -> None:
    """The files a run leaves when killed right after config.json appeared (and mid-write)."""
    _cfg(run_dir, seed=7, lr_actor=0.5).save(run_dir / "config.json")
    (run_dir / "evaluations.csv").write_text("step,mean_return,std_return\n50,-1.0,0.0\n")
    (run_dir / "logs" / "scalars").mkdir(parents=True)
    (run_dir / "logs" / "scalars" / "loss_qvalue.csv").write_text("50,1.0\n")
    (run_dir / "checkpoints").mkdir()
    (run_dir / "checkpoints" / ".step_000000100.pt.tmp-99999").write_bytes(b"half a checkpoint")
    (run_dir / "notes.txt").write_text("the user's own file\n")


@pytest.mark.parametrize("resume", [False, True])
def test_a_run_that_never_saved_starts_afresh(tmp_path, fresh, resume):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    _killed_before_its_first_checkpoint(run_dir)
    assert folder_state(run_dir) == "unsaved"
    with pytest.warns(UserWarning, match="starting (afresh|from step 0)"):
        train(_cfg(run_dir, resume=resume))
    assert (run_dir / "notes.txt").read_text() == "the user's own file\n"  # only the run's outputs went
    assert not list(run_dir.rglob("*.tmp-*"))
    assert (run_dir / "evaluations.csv").read_bytes() == (fresh / "evaluations.csv").read_bytes()
    mine, ref = ck.load_latest(run_dir), ck.load_latest(fresh)
    assert all(torch.equal(mine["loss"][k], ref["loss"][k]) for k in ref["loss"])


def test_overwrite_replaces_a_saved_run(tmp_path, fresh):
    run_dir = tmp_path / "run"
    shutil.copytree(fresh, run_dir)
    (run_dir / "notes.txt").write_text("mine\n")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        train(_cfg(run_dir, seed=1))
    with pytest.raises(ValueError, match="overwrite and resume clash"):
        train(_cfg(run_dir, resume=True), overwrite=True)
    with pytest.warns(UserWarning, match="overwriting the run it held"):
        train(_cfg(run_dir, seed=1), overwrite=True)
    assert TD3Config.load(run_dir / "config.json").seed == 1 and (run_dir / "notes.txt").is_file()
    assert ck.load_latest(run_dir)["config"]["seed"] == 1


def test_a_resume_removes_temporary_files_left_by_a_kill(tmp_path, fresh):
    run_dir = tmp_path / "run"
    shutil.copytree(fresh, run_dir)
    stale = [
        run_dir / "checkpoints" / ".step_000000300.pt.tmp-4242",
        run_dir / ".config.json.tmp-4242",
        run_dir / ".evaluations.csv.tmp-4242",
    ]
    for p in stale:
        p.write_bytes(b"left by kill -9")
    train(_cfg(run_dir, resume=True, total_steps=250))
    assert not any(p.exists() for p in stale)


def test_a_failed_atomic_write_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "config.json"
    path.write_text("old\n")

    def no_rename(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(atomic.os, "replace", no_rename)
    with pytest.raises(OSError, match="No space left"):
        atomic.write_text_atomic(path, "new\n")
    assert path.read_text() == "old\n" and sorted(p.name for p in tmp_path.iterdir()) == ["config.json"]


def test_csv_truncation_on_resume_is_atomic_and_drops_a_torn_last_line(tmp_path, monkeypatch):
    path = tmp_path / "evaluations.csv"
    path.write_text("step,mean_return,std_return\n100,-5.0,0.0\n200,-4.0,0.0\n300,-3.0,0.0\n40")
    written = []
    real = atomic.os.replace
    monkeypatch.setattr(atomic.os, "replace", lambda src, dst: (written.append(Path(src).name), real(src, dst)))
    truncate_csv(path, 200, has_header=True)
    assert path.read_text() == "step,mean_return,std_return\n100,-5.0,0.0\n200,-4.0,0.0\n"
    assert written == [f".evaluations.csv.tmp-{os.getpid()}"]  # replaced whole, never rewritten in place
    # The csv module ends rows with \r\n: kept byte for byte, so appended rows match the kept ones.
    path.write_bytes(b"step,mean_return,std_return\r\n100,-5.0,0.0\r\n200,-4.0,0.0\r\n")
    truncate_csv(path, 100, has_header=True)
    assert path.read_bytes() == b"step,mean_return,std_return\r\n100,-5.0,0.0\r\n"


def test_unusable_run_folders_are_refused_before_any_write(tmp_path):
    (tmp_path / "afile").write_text("x")
    with pytest.raises(RunFolderError, match="is a file, not a folder"):
        check_writable_folder(tmp_path / "afile")
    with pytest.raises(RunFolderError, match="cannot be created: .*afile is a file"):
        check_writable_folder(tmp_path / "afile" / "run")
    check_writable_folder(tmp_path / "new" / "nested")  # creatable: fine
    assert not (tmp_path / "new").exists()


def _mount(tmp_path: Path, options: str) -> Path:
    """A small tmpfs (root with mount rights only; the test is skipped elsewhere)."""
    import subprocess

    point = tmp_path / "mnt"
    point.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(point)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    return point


def _umount(point: Path) -> None:
    import subprocess

    subprocess.run(["umount", "-l", str(point)], check=True)  # lazy: the logger may still hold a file open


def test_a_read_only_file_system_is_one_clear_error(tmp_path):
    point = _mount(tmp_path, "ro,size=1m")
    try:
        with pytest.raises(RunFolderError, match="cannot be written .*is read-only"):
            train(_cfg(point / "run"))
    finally:
        _umount(point)


def test_a_full_disk_stops_the_run_keeping_its_checkpoints(tmp_path):
    """A checkpoint that does not fit: one error naming the last checkpoint, nothing half-written."""
    point = _mount(tmp_path, "size=256k")
    try:
        with pytest.raises(
            ck.CheckpointWriteError,
            match=r"could not write checkpoint .*no space left on device.*the last checkpoint is",
        ):
            # The buffer makes the later checkpoints too big for the file system.
            train(_cfg(point / "run", total_steps=1000, buffer_size=2000, checkpoint_every=50))
        files = ck.list_checkpoints(point / "run")
        assert files and all(ck.load_checkpoint(p)["step"] for p in files)  # every one whole and verified
        assert not list((point / "run").rglob("*.tmp-*"))
    finally:
        _umount(point)
