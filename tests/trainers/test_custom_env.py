"""train() with the caller's env factory, networks and several envs per run."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule
from tiny_runs import config_factory, restore_threads_fixture, tiny_pendulum
from torchrl.collectors import Collector
from torchrl.envs import GymEnv, ObservationNorm, RenameTransform, SerialEnv, StepCounter

from td3_rl._fast.collector import TransitionCollector, lean_collector_fits
from td3_rl.cli import main
from td3_rl.envs.tasks import make_env
from td3_rl.modules.networks import make_actor
from td3_rl.trainers.checkpoint import CheckpointError
from td3_rl.trainers.config import TD3Config
from td3_rl.trainers.policy import load_policy
from td3_rl.trainers.training import RunSetupError, build_trainer, train

_config = config_factory(tiny_pendulum(total_steps=400, hidden_sizes=(16, 16), batch_size=32, eval_every=0))
_restore_threads = restore_threads_fixture()


def _cfg(tmp_path, name="run", **changes) -> TD3Config:
    return _config(tmp_path / name, **changes)


def _pendulum_times(scale: float, shift: float = 0.0):
    """A factory whose env scales and shifts the observations: a transform the lean collector cannot run."""

    def create():
        return make_env("Pendulum-v1").append_transform(ObservationNorm(shift, scale, in_keys=["observation"]))

    return create


def _trained(trainer):
    try:
        trainer.train()
        return trainer.td3
    finally:
        trainer.td3.close()


def test_transforms_of_a_user_env_are_honoured(tmp_path):
    trainer = build_trainer(_cfg(tmp_path), create_env_fn=_pendulum_times(0.0, shift=5.0))
    assert isinstance(trainer.td3.collector, Collector)  # the lean collector would skip the transform
    run = _trained(trainer)
    stored = run.replay_buffer[:]
    assert len(run.replay_buffer) == 400
    for key in ("observation", ("next", "observation")):  # Pendulum's own lie in [-8, 8]
        assert torch.allclose(stored[key], torch.full_like(stored[key], 5.0), atol=1e-4)


def test_the_lean_collector_serves_only_envs_it_reproduces():
    env = make_env("Pendulum-v1")
    assert lean_collector_fits(env)
    assert not lean_collector_fits(_pendulum_times(2.0)())
    assert not lean_collector_fits(make_env("Pendulum-v1").append_transform(StepCounter(max_steps=10)))
    assert not lean_collector_fits(make_env("Pendulum-v1", from_pixels=True))
    assert not lean_collector_fits(GymEnv("Pendulum-v1", frame_skip=4))  # TorchRL repeats each action


def test_a_frame_skipping_env_trains_on_torchrls_collector(tmp_path):
    trainer = build_trainer(_cfg(tmp_path, "skip"), create_env_fn=lambda: GymEnv("Pendulum-v1", frame_skip=4))
    try:
        assert isinstance(trainer.td3.collector, Collector)
    finally:
        trainer.td3.close()


def test_make_env_as_factory_is_the_default_run(tmp_path):
    """Our own make_env passed as a factory keeps the lean collector and the same numbers."""
    default = train(_cfg(tmp_path, "default"))
    trainer = build_trainer(_cfg(tmp_path, "factory"), create_env_fn=lambda: make_env("Pendulum-v1"))
    assert isinstance(trainer.td3.collector, TransitionCollector)
    run = _trained(trainer)
    assert run.last_eval["mean"] == default["final_eval_mean"]


def _wide_actor(env, config):
    return make_actor(env.action_spec, env.observation_spec["observation"].shape[-1], hidden_sizes=(24,))


def _normed_critic(env, config):
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_dim = env.action_spec.shape[-1]
    net = torch.nn.Sequential(
        torch.nn.Linear(obs_dim + act_dim, 32), torch.nn.LayerNorm(32), torch.nn.ReLU(), torch.nn.Linear(32, 1)
    )

    class Critic(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.net = net

        def forward(self, observation, action):
            return self.net(torch.cat([observation, action], -1))

    return TensorDictModule(Critic(), in_keys=["observation", "action"], out_keys=["state_action_value"])


def test_own_networks_train_and_load_back(tmp_path):
    trainer = build_trainer(_cfg(tmp_path), actor_fn=_wide_actor, critic_fn=_normed_critic)
    run = trainer.td3
    critic_before = [p.clone() for p in run.loss.qvalue_network_params.values(True, True)]
    _trained(trainer)
    widths = [m.out_features for m in run.actor.modules() if isinstance(m, torch.nn.Linear)]
    assert widths == [24, 1]
    assert any(isinstance(m, torch.nn.LayerNorm) for m in run.loss.qvalue_network.modules())
    moved = [not torch.equal(a, b) for a, b in zip(critic_before, run.loss.qvalue_network_params.values(True, True))]
    assert all(moved)
    with pytest.raises(CheckpointError, match="_wide_actor"):
        load_policy(run.run_dir)
    env = make_env("Pendulum-v1")
    policy = load_policy(run.run_dir, actor=_wide_actor(env, run.config))
    obs = torch.randn(5, 3)
    with torch.no_grad():
        expected = run.actor.module(obs).numpy()
    assert (policy.predict(obs.numpy()) == expected).all()


@pytest.mark.parametrize("num_envs", [2, 4])
def test_several_envs_keep_the_updates_per_step(tmp_path, num_envs):
    one = _trained(build_trainer(_cfg(tmp_path, "one", updates_per_step=0.5, frames_per_batch=40)))
    many = build_trainer(_cfg(tmp_path, "many", updates_per_step=0.5, frames_per_batch=40, num_envs=num_envs))
    assert tuple(many.td3.env.batch_size) == (num_envs,)
    assert isinstance(many.td3.collector, Collector)
    run = _trained(many)
    assert len(run.replay_buffer) == len(one.replay_buffer) == 400
    assert run.hook.num_updates == one.hook.num_updates
    # Every env contributed its own trajectory (seeded seed, seed + 1, ...).
    first = run.replay_buffer[:num_envs]["observation"]
    assert len({tuple(o.tolist()) for o in first}) == num_envs
    assert run.last_eval is not None and torch.isfinite(torch.tensor(run.last_eval["mean"]))


@pytest.mark.slow
def test_parallel_envs_give_the_serial_result(tmp_path):
    serial = train(_cfg(tmp_path, "serial", num_envs=2))
    parallel = train(_cfg(tmp_path, "parallel", num_envs=2, batched_env="parallel"))
    assert parallel["final_eval_mean"] == serial["final_eval_mean"]


def test_batched_runs_resume(tmp_path):
    cfg = _cfg(tmp_path, num_envs=2, checkpoint_every=200, save_buffer=True)
    train(cfg.replace(total_steps=200))
    summary = train(cfg.replace(resume=True))
    assert summary["steps"] == 400


def _pendulum():
    return make_env("Pendulum-v1")


def test_a_user_env_run_is_not_taken_for_its_task(tmp_path, capsys):
    # The config's task (halfcheetah by default) does not describe the env of create_env_fn.
    cfg = _cfg(tmp_path, task="halfcheetah", checkpoint_every=200, save_buffer=True)
    train(cfg.replace(total_steps=200), create_env_fn=_pendulum)
    assert load_policy(cfg.run_dir).env_builder.endswith("._pendulum")
    with pytest.raises(RunSetupError, match=r"create_env_fn=.*\._pendulum: resume it in Python"):
        train(cfg.replace(resume=True))
    assert main(["eval", cfg.run_dir, "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert "trained on the env of create_env_fn=" in err and "td3-rl eval cannot rebuild" in err
    assert train(cfg.replace(resume=True), create_env_fn=_pendulum)["steps"] == 400
    assert load_policy(_trained(build_trainer(_cfg(tmp_path, "task"))).run_dir).env_builder == "td3_rl.make_env"


def test_bad_factories_and_builders_are_refused(tmp_path):
    with pytest.raises(TypeError, match="must return a TorchRL EnvBase"):
        build_trainer(_cfg(tmp_path, "a"), create_env_fn=lambda: "Pendulum-v1")
    with pytest.raises(TypeError, match="callable that builds"):
        build_trainer(_cfg(tmp_path, "b"), create_env_fn=make_env("Pendulum-v1"))
    with pytest.raises(RunSetupError, match="batched env"):
        build_trainer(_cfg(tmp_path, "c"), create_env_fn=lambda: SerialEnv(2, lambda: make_env("Pendulum-v1")))
    with pytest.raises(RunSetupError, match="video"):
        build_trainer(_cfg(tmp_path, "d", video=True), create_env_fn=lambda: make_env("Pendulum-v1"))
    with pytest.raises(TypeError, match="actor_fn must return a TensorDictModule"):
        build_trainer(_cfg(tmp_path, "e"), actor_fn=lambda env, cfg: torch.nn.Linear(3, 1))

    def renamed():
        return make_env("Pendulum-v1").append_transform(RenameTransform(["observation"], ["state"]))

    with pytest.raises(RunSetupError, match="pass actor_fn and critic_fn"):
        build_trainer(_cfg(tmp_path, "f"), create_env_fn=renamed)


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"num_envs": 0}, "num_envs must lie in"),
        ({"num_envs": 3}, "must be a multiple of num_envs"),
        ({"batched_env": "threads"}, "batched_env must be"),
        ({"init_random_steps": 400}, "init_random_steps .400. must be below total_steps .400."),
    ],
)
def test_config_refuses(changes, match, tmp_path):
    with pytest.raises(ValueError, match=match):
        _cfg(tmp_path, **changes).validate()


def _state_env():
    return make_env("Pendulum-v1").append_transform(RenameTransform(["observation"], ["state"], create_copy=False))


def _on_state(builder):
    return lambda env, cfg: builder(env.action_spec, 3, hidden_sizes=(16, 16), observation_key="state")


def test_a_policy_of_an_env_without_a_flat_observation_loads_and_exports(tmp_path):
    import numpy as np

    from td3_rl.modules.networks import make_critic
    from td3_rl.trainers.export import export_policy

    cfg = _cfg(tmp_path, total_steps=200)
    train(cfg, create_env_fn=_state_env, actor_fn=_on_state(make_actor), critic_fn=_on_state(make_critic))
    with pytest.warns(UserWarning, match="takes observations"):
        policy = load_policy(cfg.run_dir, actor=_on_state(make_actor)(_state_env(), cfg))
    assert policy.obs_dim == 3 and policy.predict(np.zeros(3)).shape == (1,)
    with pytest.warns(UserWarning):
        path = export_policy(policy, tmp_path / "actor.pt2")
    assert torch.export.load(str(path)).module()(torch.zeros(4, 3)).shape == (4, 1)


def test_a_sequential_actor_predicts_and_exports_its_action(tmp_path):
    import numpy as np
    from tensordict.nn import TensorDictSequential

    from td3_rl.trainers.export import export_policy

    def actor_fn(env, cfg):
        body = TensorDictModule(
            torch.nn.Sequential(torch.nn.Linear(3, 16), torch.nn.ReLU()), ["observation"], ["hidden"]
        )
        head = TensorDictModule(torch.nn.Sequential(torch.nn.Linear(16, 1), torch.nn.Tanh()), ["hidden"], ["action"])
        return TensorDictSequential(body, head)

    cfg = _cfg(tmp_path, total_steps=200)
    train(cfg, actor_fn=actor_fn)
    policy = load_policy(cfg.run_dir, actor=actor_fn(None, cfg))
    action = policy.predict(np.zeros((2, 3)))
    assert action.shape == (2, 1)
    program = torch.export.load(str(export_policy(policy, tmp_path / "actor.pt2"))).module()
    assert np.allclose(program(torch.zeros(2, 3)).numpy(), action)
    with pytest.raises(ValueError, match="exports with format='export' only"):
        export_policy(policy, tmp_path / "actor.ts", format="torchscript")
