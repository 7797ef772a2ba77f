"""Our TD3Loss swapped into code written against TorchRL's TD3Loss."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, LazyTensorStorage, PrioritizedSampler, TensorDictReplayBuffer
from torchrl.objectives import SoftUpdate
from torchrl.trainers.algorithms.td3 import TD3OptimizationStepper

from td3_rl import TD3Loss, make_actor, make_critic


def _loss_and_data(n=64):
    torch.manual_seed(0)
    spec = Bounded(-2.0, 2.0, shape=(1,))
    loss = TD3Loss(make_actor(spec, 3, hidden_sizes=(16,)), make_critic(spec, 3, hidden_sizes=(16,)), action_spec=spec)
    data = TensorDict(
        {
            "observation": torch.randn(n, 3),
            "action": torch.rand(n, 1) * 4 - 2,
            "next": {
                "observation": torch.randn(n, 3),
                "reward": torch.randn(n, 1),
                "done": torch.zeros(n, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )
    return loss, data


class _TrainerView:
    """The attributes TD3OptimizationStepper reads from a torchrl Trainer."""

    def __init__(self, loss, replay_buffer):
        self.loss_module = loss
        self.replay_buffer = replay_buffer
        self.clip_grad_norm = True
        self.clip_norm = None

    def compute_loss(self, batch, method=None):  # same body as torchrl.trainers.Trainer.compute_loss
        return self.loss_module(batch) if method is None else getattr(self.loss_module, method)(batch)


@pytest.mark.needs_per
def test_torchrl_stepper_softupdate_and_prioritized_buffer_drive_our_loss():
    loss, data = _loss_and_data()
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(100),
        sampler=PrioritizedSampler(100, alpha=0.6, beta=0.4),
        batch_size=16,
        priority_key="td_error",
    )
    rb.extend(data)
    opt_pi = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=1e-3)
    opt_q = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=1e-3)
    stepper = TD3OptimizationStepper(opt_pi, opt_q, policy_update_delay=2)
    updater = SoftUpdate(loss, tau=0.005)
    view = _TrainerView(loss, rb)
    actor_before = loss.actor_network_params.clone()
    target_before = loss.target_qvalue_network_params.clone()
    for _ in range(4):
        out = stepper.step(view, rb.sample())
        updater.step()
        assert torch.isfinite(out["loss_qvalue"]) and torch.isfinite(out["loss_actor"])
    assert not (loss.actor_network_params == actor_before).all()
    assert not (loss.target_qvalue_network_params == target_before).all()
    # priorities were written back from our td_error
    assert rb.sample(return_info=True)[1]["priority_weight"].std() > 0


def test_real_torchrl_trainer_runs_our_loss():
    from torchrl.collectors import Collector
    from torchrl.envs import GymEnv
    from torchrl.trainers import Trainer
    from torchrl.trainers.trainers import ReplayBufferTrainer

    torch.manual_seed(0)
    env = GymEnv("Pendulum-v1")
    spec = env.action_spec
    actor = make_actor(spec, env.observation_spec, hidden_sizes=(16,))
    loss = TD3Loss(actor, make_critic(spec, env.observation_spec, hidden_sizes=(16,)), action_spec=spec)
    collector = Collector(env, actor, frames_per_batch=50, total_frames=150)
    opt_pi = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=1e-3)
    opt_q = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=1e-3)
    trainer = Trainer(
        collector=collector,
        total_frames=150,
        frame_skip=1,
        optim_steps_per_batch=3,
        loss_module=loss,
        optimization_stepper=TD3OptimizationStepper(opt_pi, opt_q),
        target_net_updater=SoftUpdate(loss, tau=0.01),
        progress_bar=False,
    )
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=32)
    ReplayBufferTrainer(rb, batch_size=32, flatten_tensordicts=True).register(trainer)
    before = loss.qvalue_network_params.clone()
    trainer.train()
    assert not (loss.qvalue_network_params == before).all()
    collector.shutdown()


def test_state_dicts_load_both_ways_with_torchrls_td3loss():
    from torchrl.objectives import TD3Loss as TorchRLTD3Loss

    spec = Bounded(torch.tensor([-2.0, 0.0]), torch.tensor([2.0, 5.0]), shape=(2,))
    actor, critic = make_actor(spec, 3, hidden_sizes=(8,)), make_critic(spec, 3, hidden_sizes=(8,))
    ours, theirs = TD3Loss(actor, critic, action_spec=spec), TorchRLTD3Loss(actor, critic, action_spec=spec)
    assert set(ours.state_dict()) == set(theirs.state_dict())
    theirs.load_state_dict(ours.state_dict())
    wider = Bounded(torch.tensor([-4.0, 0.0]), torch.tensor([4.0, 1.0]), shape=(2,))
    other = TorchRLTD3Loss(actor, critic, action_spec=wider)
    ours.load_state_dict(other.state_dict())  # the bounds come with it, and the noise scale follows them
    assert ours.action_scale.tolist() == [4.0, 0.5]
    old = {**ours.state_dict(), "action_scale": torch.ones(2)}  # a checkpoint of an earlier td3_rl
    ours.load_state_dict(old)
    assert ours.action_scale.tolist() == [4.0, 0.5]
