"""``video=True``: a renderer that fails is found before training, and a video that fails at
the end costs nothing of the run (the final checkpoint comes first)."""

from __future__ import annotations

import sys

import pytest
from tiny_runs import config_factory, restore_threads_fixture, tiny_pendulum

from td3_rl.envs import render
from td3_rl.envs.render import RenderError, check_rendering
from td3_rl.trainers import schedule, training
from td3_rl.trainers.checkpoint import list_checkpoints
from td3_rl.trainers.run import RunSetupError
from td3_rl.trainers.training import train

_cfg = config_factory(tiny_pendulum(total_steps=150, hidden_sizes=(8,), eval_every=0, video=True))
_restore_threads = restore_threads_fixture()


class _BrokenRenderer:
    """A gymnasium env whose renderer fails as an OpenGL backend without its library does."""

    spec = None
    render_mode = "rgb_array"

    def render(self):
        raise AttributeError("'OffScreenViewer' object has no attribute 'opengl_context'")


def test_a_failing_renderer_is_a_render_error_with_its_first_line(monkeypatch):
    monkeypatch.setattr(render, "raw_gym_env", lambda env: _BrokenRenderer())
    with pytest.raises(RenderError, match="cannot render this env: 'OffScreenViewer' object has no attribute"):
        render.render_frame(object())
    assert issubclass(RenderError, RuntimeError)


def test_check_rendering_reports_without_frames_of_the_renderer(monkeypatch):
    monkeypatch.setattr(render, "raw_gym_env", lambda env: _BrokenRenderer())
    hook = sys.unraisablehook
    with pytest.raises(RenderError) as caught:
        check_rendering("Pendulum-v1")
    error = caught.value
    assert error.__cause__ is None and error.__context__ is None  # nothing holds the half-built renderer
    assert caught.traceback[-1].name == "check_rendering"
    assert sys.unraisablehook is hook  # put back


def test_train_refuses_a_video_it_cannot_render_before_writing(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pygame", None)  # Pendulum renders with pygame
    run_dir = tmp_path / "run"
    with pytest.raises(RunSetupError, match="video=True, but no video can be recorded here: cannot render Pendulum-v1"):
        train(_cfg(run_dir))
    assert not run_dir.exists()


def test_a_video_failing_at_the_end_warns_and_keeps_the_final_checkpoint(tmp_path, monkeypatch):
    monkeypatch.setattr(training, "check_rendering", lambda task: None)  # the check passed; the end fails

    def no_renderer(task, **kwargs):
        raise RenderError("cannot render Pendulum-v1: the display went away")

    monkeypatch.setattr(schedule, "make_env", no_renderer)
    run_dir = tmp_path / "run"
    with pytest.warns(UserWarning, match=r"could not record .*final\.mp4 \(cannot render Pendulum-v1: the display"):
        summary = train(_cfg(run_dir))
    assert summary["steps"] == 150
    assert [p.name for p in list_checkpoints(run_dir)] == ["step_000000150.pt"]
    assert not (run_dir / "final.mp4").exists()
