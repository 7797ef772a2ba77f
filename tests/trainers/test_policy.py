"""A trained policy in two lines: load (latest, best, a step, a file), predict on numpy, export, the CLI."""

from __future__ import annotations

import csv
import warnings

import numpy as np
import pytest
import torch
from tensordict import TensorDict

import td3_rl
import td3_rl.trainers.checkpoint as ck
from td3_rl.cli import main
from td3_rl.trainers.config import TD3Config
from td3_rl.trainers.export import export_policy, read_metadata
from td3_rl.trainers.policy import Policy, load_policy
from td3_rl.trainers.training import train

STEPS = 600


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A short Pendulum run: evaluations at 200, 400, 600; checkpoints 400 and 600 kept (keep=2)."""
    run_dir = tmp_path_factory.mktemp("pendulum") / "run"
    cfg = TD3Config(
        task="Pendulum-v1",
        total_steps=STEPS,
        init_random_steps=200,
        hidden_sizes=(16, 16),
        batch_size=16,
        eval_every=200,
        eval_episodes=1,
        checkpoint_every=200,
        progress=False,
        threads=1,
        run_dir=str(run_dir),
    )
    train(cfg)
    return run_dir


def _evaluations(run_dir) -> list[tuple[int, float]]:
    with open(run_dir / "evaluations.csv", newline="") as f:
        return [(int(r["step"]), float(r["mean_return"])) for r in csv.DictReader(f)]


def test_two_lines_latest_policy_predicts_single_and_batched(run):
    policy = td3_rl.load_policy(run)
    assert isinstance(policy, Policy) and td3_rl.load_policy is load_policy
    assert (policy.step, policy.obs_dim, policy.act_dim, policy.config.task) == (STEPS, 3, 1, "Pendulum-v1")
    assert policy.path.name == "step_000000600.pt"
    obs = np.random.default_rng(0).normal(size=(7, 3))  # float64 in: converted
    batch = policy.predict(obs)
    assert batch.shape == (7, 1) and batch.dtype == np.float32
    assert np.all(np.abs(batch) <= 2.0)  # Pendulum's bounds
    single = policy.predict(obs[2])
    assert single.shape == (1,) and np.array_equal(single, batch[2])
    assert np.array_equal(policy.predict(obs.tolist()), batch)  # lists, tensors too
    assert np.array_equal(policy.predict(torch.as_tensor(obs)), batch)
    assert np.array_equal(policy.predict(obs), batch)  # deterministic
    td = TensorDict({"observation": torch.as_tensor(obs, dtype=torch.float32)}, [7])
    assert np.array_equal(policy.module(td)["action"].detach().numpy(), batch)
    module, config = policy  # unpacks as the (module, config) pair
    assert module is policy.module and config is policy.config


@pytest.mark.parametrize("shape", [(4,), (2, 4), (2, 3, 3), ()])
def test_a_wrong_observation_shape_is_a_clear_error(run, shape):
    with pytest.raises(ValueError, match=r"expected one observation of shape \(3,\) or a batch of shape \(batch, 3\)"):
        load_policy(run).predict(np.zeros(shape))


def test_best_checkpoint_holds_the_best_evaluation_and_is_never_rotated(run):
    rows = _evaluations(run)
    assert [s for s, _ in rows] == [200, 400, 600]
    best_step, best_mean = max(rows, key=lambda r: r[1])  # the first of equal maxima
    assert [p.name for p in ck.list_checkpoints(run)] == ["step_000000400.pt", "step_000000600.pt"]
    assert (ck.checkpoint_dir(run) / "best.pt").is_file()
    best = load_policy(run, "best")
    assert best.path.name == "best.pt" and best.step == best_step
    assert load_policy(run, "best.pt").step == best_step
    with pytest.raises(FileNotFoundError, match=r"\(it has: step_000000400, step_000000600, best\)"):
        load_policy(run, 123)
    assert best.evaluation["mean"] == pytest.approx(best_mean)
    if best_step in (400, 600):  # the same state as the periodic checkpoint of that step
        same = load_policy(run, best_step)
        obs = np.random.default_rng(1).normal(size=(5, 3))
        assert np.array_equal(same.predict(obs), best.predict(obs))


@pytest.mark.filterwarnings("ignore:.*holds no replay buffer")
def test_a_resumed_run_keeps_its_best_so_far(run, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(run, copy)
    before = load_policy(copy, "best")
    cfg = TD3Config.load(copy / "config.json").replace(run_dir=str(copy), resume=True, total_steps=STEPS + 200)
    train(cfg)
    rows = _evaluations(copy)
    assert [s for s, _ in rows] == [200, 400, 600, 800]
    best_step, best_mean = max(rows, key=lambda r: r[1])
    after = load_policy(copy, "best")
    assert after.step == best_step and after.evaluation["mean"] == pytest.approx(best_mean)
    if best_step != 800:  # the resumed evaluation did not beat it: best.pt was left alone
        assert after.step == before.step


def test_pick_a_checkpoint_by_step_or_file_and_clear_errors(run, tmp_path):
    assert load_policy(run, 400).step == 400
    assert load_policy(run, "step_400").step == 400
    path = ck.checkpoint_dir(run) / "step_000000400.pt"
    assert load_policy(run, path).step == 400 and load_policy(path).step == 400
    with pytest.raises(FileNotFoundError, match="has no checkpoint '200'.*step_000000400"):
        load_policy(run, 200)  # rotated away
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_policy(tmp_path / "missing")
    (tmp_path / "old" / "checkpoints").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="has no best checkpoint"):
        load_policy(tmp_path / "old", "best")


@pytest.mark.parametrize("fmt", ["export", "torchscript"])
def test_exported_actor_matches_the_policy(run, tmp_path, fmt):
    policy = load_policy(run)
    path = export_policy(policy, tmp_path / f"actor.{fmt}", format=fmt)
    if fmt == "export":
        program = torch.export.load(str(path)).module()
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)  # PyTorch deprecates TorchScript
            program = torch.jit.load(str(path))
    rng = np.random.default_rng(2)
    for batch in (1, 2, 33):
        obs = rng.normal(size=(batch, 3)).astype(np.float32)
        got = program(torch.from_numpy(obs)).detach().numpy()
        np.testing.assert_allclose(got, policy.predict(obs), rtol=1e-6, atol=1e-6)
    meta = read_metadata(path)
    assert (meta["format"], meta["task"], meta["step"], meta["obs_dim"], meta["act_dim"]) == (
        fmt,
        "Pendulum-v1",
        STEPS,
        3,
        1,
    )
    assert meta["action_low"] == [-2.0] and meta["action_high"] == [2.0]
    with pytest.raises(ValueError, match="format must be one of"):
        export_policy(policy, tmp_path / "x", format="onnx")


def test_cli_export_and_eval_with_a_chosen_checkpoint(run, tmp_path, capsys):
    out = tmp_path / "actor.pt2"
    assert main(["export", str(run), "-o", str(out), "--checkpoint", "best"]) == 0
    text = capsys.readouterr().out
    assert text.startswith(f"wrote {out}: Pendulum-v1 actor of best.pt") and "[batch, 3] -> actions [batch, 1]" in text
    obs = torch.randn(4, 3)
    np.testing.assert_allclose(
        torch.export.load(str(out)).module()(obs).numpy(), load_policy(run, "best").predict(obs.numpy()), atol=1e-6
    )
    assert main(["eval", str(run), "--checkpoint", "400", "--episodes", "1"]) == 0
    assert "step_000000400.pt (step 400)" in capsys.readouterr().out
    assert main(["eval", str(run), "--checkpoint", "123", "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("td3-rl eval: error: run folder") and "has no checkpoint '123'" in err and "\n" not in err


def test_readme_policy_example_runs(run, tmp_path, monkeypatch):
    from pathlib import Path

    readme = (Path(__file__).parents[2] / "README.md").read_text()
    code = readme.split("## A trained policy in two lines")[1].split("```python\n")[1].split("```")[0]
    assert code.count('"runs/hopper/seed0"') == 2
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(code.replace('"runs/hopper/seed0"', repr(str(run))), "README.md", "exec"), scope)
    assert scope["action"].shape == (1,) and scope["actions"].shape == (32, 1)
    assert scope["config"].task == "Pendulum-v1" and (tmp_path / "hopper.pt2").is_file()


# --------------------------------------------------------------------- a create_env_fn run's transforms
def half_pendulum():
    """Pendulum with its observations halved and shifted: a transform of the user's env."""
    from torchrl.envs import ObservationNorm

    from td3_rl.envs.tasks import make_env

    return make_env("Pendulum-v1").append_transform(ObservationNorm(1.0, 0.5, in_keys=["observation"]))


@pytest.fixture(scope="module")
def user_env_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("half-pendulum") / "run"
    cfg = TD3Config(
        task="Pendulum-v1",
        total_steps=300,
        init_random_steps=100,
        hidden_sizes=(16, 16),
        batch_size=16,
        eval_every=0,
        eval_episodes=1,
        progress=False,
        threads=1,
        run_dir=str(run_dir),
    )
    train(cfg, create_env_fn=half_pendulum)
    return run_dir


def _raw_and_transformed(n: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Raw Pendulum observations, and what the env of half_pendulum hands the actor for them."""
    raw = (np.random.default_rng(3).uniform(-1, 1, size=(n, 3)) * [1, 1, 8]).astype(np.float32)
    norm = half_pendulum().transform[-1]
    transformed = norm(TensorDict({"observation": torch.from_numpy(raw)}, [n]))["observation"]
    return raw, transformed.numpy()


def test_a_policy_loaded_with_its_env_acts_on_raw_observations(user_env_run):
    raw, transformed = _raw_and_transformed()
    with pytest.warns(UserWarning, match=r"after the transforms of the env of create_env_fn=.*half_pendulum"):
        as_trained = load_policy(user_env_run)  # without env=: the actor's input as it is, and it says so
    assert not as_trained.transforms_known and "takes transformed observations" in repr(as_trained)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        policy = load_policy(user_env_run, env=half_pendulum())
    assert policy.observation_transform.descriptions == ["ObservationNorm(loc=1.0, scale=0.5, standard_normal=False)"]
    assert policy.input.startswith("raw observations [batch, 3] of the env of ")
    assert np.array_equal(policy.predict(raw), as_trained.predict(transformed))  # the env's own float ops
    np.testing.assert_allclose(policy.predict(raw[0]), policy.predict(raw)[0], rtol=1e-6)  # one row: other kernels
    assert not np.allclose(as_trained.predict(raw), policy.predict(raw))  # raw into the bare actor: other actions


@pytest.mark.parametrize("fmt", ["export", "torchscript"])
def test_the_exported_program_carries_the_envs_transforms_and_says_so(user_env_run, tmp_path, fmt):
    raw, transformed = _raw_and_transformed()
    policy = load_policy(user_env_run, env=half_pendulum())
    path = export_policy(policy, tmp_path / "actor", format=fmt)
    if fmt == "export":
        program = torch.export.load(str(path)).module()
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)  # PyTorch deprecates TorchScript
            program = torch.jit.load(str(path))
    np.testing.assert_allclose(program(torch.from_numpy(raw)).numpy(), policy.predict(raw), rtol=1e-6, atol=1e-6)
    meta = read_metadata(path)
    assert meta["transforms"] == ["ObservationNorm(loc=1.0, scale=0.5, standard_normal=False)"]
    assert meta["input"].startswith("raw observations [batch, 3]") and meta["env_builder"].endswith("half_pendulum")
    # Exported without its env, the program takes transformed observations: the note and a warning say so.
    with pytest.warns(UserWarning):
        bare = load_policy(user_env_run)
    with pytest.warns(UserWarning, match="the exported program takes observations .* after the transforms"):
        path = export_policy(bare, tmp_path / "bare", format=fmt)
    meta = read_metadata(path)
    assert meta["transforms"] is None and "load_policy(run, env=create_env_fn())" in meta["input"]


def test_a_make_env_run_exports_with_no_transform_to_apply(run, tmp_path):
    meta = read_metadata(export_policy(load_policy(run), tmp_path / "actor.pt2"))
    assert meta["transforms"] == [] and meta["input"].startswith("observations [batch, 3] of make_env('Pendulum-v1')")


def test_a_transform_the_policy_cannot_carry_is_refused_in_one_line(user_env_run):
    from torchrl.envs import CatFrames, SerialEnv

    def framed():
        return half_pendulum().append_transform(CatFrames(2, dim=-1, in_keys=["observation"]))

    with pytest.raises(ValueError) as err:
        load_policy(user_env_run, env=framed())
    assert "the env's CatFrames transforms 'observation', which the policy cannot carry" in str(err.value)
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="pass one env as create_env_fn"):
        load_policy(user_env_run, env=SerialEnv(2, half_pendulum))
    with pytest.raises(TypeError, match="env must be a TorchRL env"):
        load_policy(user_env_run, env="Pendulum-v1")


def test_the_exported_program_takes_float64_and_one_observation_as_a_batch_of_one(run, tmp_path):
    """gymnasium's MuJoCo envs give float64; a torch.export program's rank is fixed: [batch, obs_dim]."""
    policy = load_policy(run)
    program = torch.export.load(str(export_policy(policy, tmp_path / "actor.pt2"))).module()
    obs = np.random.default_rng(4).normal(size=(5, 3))  # float64
    out = program(torch.from_numpy(obs))
    assert out.dtype == torch.float32
    np.testing.assert_allclose(out.numpy(), policy.predict(obs), rtol=1e-6, atol=1e-6)
    one = program(torch.from_numpy(obs[0])[None])[0]  # one observation, as the note says
    np.testing.assert_allclose(one.numpy(), policy.predict(obs[0]), rtol=1e-6, atol=1e-6)
    assert "one observation: obs[None]" in read_metadata(tmp_path / "actor.pt2")["input"]


def test_the_exported_program_refuses_an_unbatched_observation_in_one_line(run, tmp_path):
    """A program written by `td3-rl export` and loaded as torch documents, called with one [obs_dim] row."""
    out = tmp_path / "actor.pt2"
    assert main(["export", str(run), "--output", str(out)]) == 0
    program = torch.export.load(str(out)).module()
    with pytest.raises(RuntimeError) as err:
        program(torch.zeros(3))
    message = str(err.value)
    assert message.startswith("Unexpected number of dimensions in input") and "\n" not in message
    assert "got torch.Size([3])" in message
    with pytest.raises(RuntimeError, match=r"shape\[1\] to be equal to 3, but got 4"):
        program(torch.zeros(2, 4))  # another env's observations


@pytest.mark.parametrize("bad", [123, None, 1.5])
def test_load_policy_of_something_that_is_no_path_is_a_one_line_type_error(bad):
    with pytest.raises(TypeError) as err:
        td3_rl.load_policy(bad)
    assert str(err.value).startswith(
        "load_policy(run=...) must be a run folder or checkpoint path"
    ) and "\n" not in str(err.value)


def test_the_eval_hint_for_a_create_env_fn_run_runs_as_written(user_env_run, capsys):
    """td3-rl eval refuses such a run and names the Python call that evaluates it: that call works."""
    import re

    assert main(["eval", str(user_env_run), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    call = re.search(r"td3_rl\.evaluate_policy\([^\n]*?, env, \d+\)", err).group(0)
    env = half_pendulum()
    with pytest.warns(UserWarning):
        result = eval(call, {"td3_rl": td3_rl, "run": str(user_env_run), "env": env})
    assert len(result["returns"]) == 10 and np.isfinite(result["mean"])
