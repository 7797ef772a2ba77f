"""DelayedUpdateHook inside a torchrl Trainer composed with TorchRL's own hooks.

What TorchRL 0.15's steppers honour, the hook honours (gradient clipping, priorities
however the buffer was registered, ``post_loss`` hooks); what it cannot honour is
refused at the first step with the fix.
"""

from __future__ import annotations

import copy
import warnings

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torch.optim.lr_scheduler import ExponentialLR, ReduceLROnPlateau, StepLR
from torchrl.data import Bounded, LazyTensorStorage, PrioritizedSampler, TensorDictReplayBuffer
from torchrl.objectives import SoftUpdate
from torchrl.trainers import Trainer
from torchrl.trainers.algorithms.td3 import TD3OptimizationStepper
from torchrl.trainers.trainers import LRSchedulerHook, OptimizerHook, ReplayBufferTrainer, TargetNetUpdaterHook

from td3_rl import AdditiveGaussianExploration, TargetUpdater, TD3Loss, make_actor, make_critic
from td3_rl.trainers import stepper_contract
from td3_rl.trainers.hook import DelayedUpdateHook

SPEC = Bounded(-2.0, 2.0, shape=(1,))
HIDDEN = (32, 32)


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny networks gain nothing from a second thread, and on a busy machine lose a lot."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _loss() -> TD3Loss:
    torch.manual_seed(0)
    return TD3Loss(
        make_actor(SPEC, 3, hidden_sizes=HIDDEN), make_critic(SPEC, 3, hidden_sizes=HIDDEN), action_spec=SPEC
    )


def _hook(loss, opt=torch.optim.Adam, lr=1e-3, **kw) -> DelayedUpdateHook:
    return DelayedUpdateHook(
        loss,
        opt(list(loss.qvalue_network_params.values(True, True)), lr=lr),
        opt(list(loss.actor_network_params.values(True, True)), lr=lr),
        TargetUpdater(loss, tau=0.005),
        **kw,
    )


def _batch(n: int = 32, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(n, 3, generator=g),
            "action": torch.rand(n, 1, generator=g) * 4 - 2,
            "next": {
                "observation": torch.randn(n, 3, generator=g),
                "reward": 10 * torch.randn(n, 1, generator=g),
                "done": torch.zeros(n, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def _per_buffer(priority_key="td_error") -> TensorDictReplayBuffer:
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(2000),
        sampler=PrioritizedSampler(2000, alpha=0.6, beta=0.4),
        batch_size=32,
        priority_key=priority_key,
    )


def _bare_trainer(loss, hook, **kw) -> Trainer:
    """A Trainer whose optimisation loop is driven with ``trainer.optim_steps(batch)``."""
    return Trainer(
        collector=None,
        total_frames=1,
        frame_skip=1,
        optim_steps_per_batch=2,
        loss_module=loss,
        optimization_stepper=hook,
        progress_bar=False,
        **kw,
    )


def _pendulum_trainer(loss, hook, total=300, random=100, **kw) -> Trainer:
    from torchrl.collectors import Collector
    from torchrl.envs import GymEnv

    env = GymEnv("Pendulum-v1")
    env.set_seed(0)
    policy = TensorDictSequential(loss.actor_network, AdditiveGaussianExploration(env.action_spec, sigma=0.1))
    collector = Collector(env, policy, frames_per_batch=50, total_frames=total, init_random_frames=random)
    return Trainer(
        collector=collector,
        total_frames=total,
        frame_skip=1,
        optim_steps_per_batch=50,
        loss_module=loss,
        optimizer=None,
        optimization_stepper=hook,
        progress_bar=False,
        **kw,
    )


def test_the_private_trainer_attributes_read_still_exist():
    trainer = _bare_trainer(_loss(), None)
    for name in (*stepper_contract.OP_LISTS, "_modules"):
        assert hasattr(trainer, name), name


# ------------------------------------------------------------------------------------- clipping
@pytest.mark.parametrize("clip_grad_norm", [True, False])
def test_clip_norm_clips_each_optimizer_as_torchrls_td3_stepper(clip_grad_norm):
    """Two steps (critic, critic + actor) against TD3OptimizationStepper: the same parameters."""
    ours, theirs = _loss(), _loss()
    hook = _hook(ours, torch.optim.SGD, lr=1.0, manual_grads=False)
    opt_q = torch.optim.SGD(list(theirs.qvalue_network_params.values(True, True)), lr=1.0)
    opt_pi = torch.optim.SGD(list(theirs.actor_network_params.values(True, True)), lr=1.0)
    stepper = TD3OptimizationStepper(opt_pi, opt_q, policy_update_delay=2)
    clip = dict(clip_norm=1e-3, clip_grad_norm=clip_grad_norm)
    trainers = (_bare_trainer(ours, hook, **clip), _bare_trainer(theirs, stepper, **clip))
    for trainer in trainers:
        torch.manual_seed(5)
        trainer.optim_steps(_batch())  # optim_steps_per_batch=2
    for name in ("qvalue_network_params", "actor_network_params"):
        for a, b in zip(getattr(ours, name).values(True, True), getattr(theirs, name).values(True, True)):
            torch.testing.assert_close(a, b, rtol=0, atol=0)


def _critic_movement(loss, before) -> float:
    after = loss.qvalue_network_params.values(True, True)
    return sum((a - b).square().sum() for a, b in zip(after, before.values(True, True))).sqrt().item()


@pytest.mark.parametrize("manual_grads", [None, False])
def test_clip_norm_bounds_the_critics_movement_in_a_pendulum_trainer(manual_grads):
    """SGD with lr 1: every critic step moves the critics by at most clip_norm."""
    loss = _loss()
    hook = _hook(loss, torch.optim.SGD, lr=1.0, manual_grads=manual_grads)
    before = loss.qvalue_network_params.clone()
    _pendulum_trainer(loss, hook, clip_norm=1e-3).train()
    assert hook.num_updates == 250
    assert 0 < _critic_movement(loss, before) <= hook.num_updates * 1e-3 * (1 + 1e-4)
    # Unclipped, one step of the same optimizer moves them by far more.
    loss = _loss()
    before = loss.qvalue_network_params.clone()
    _bare_trainer(loss, _hook(loss, torch.optim.SGD, lr=1.0, manual_grads=manual_grads)).optim_steps(_batch())
    assert _critic_movement(loss, before) > 1.0


# ----------------------------------------------------------------------------------- priorities
def _priority_spread(rb) -> float:
    return rb.sample(return_info=True)[1]["priority_weight"].std().item()


def _register_torchrl_buffer_hook(trainer, rb):
    """TorchRL's documented way: ReplayBufferTrainer(...).register(trainer)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # torchrl deprecates the post_loss stage
        ReplayBufferTrainer(rb, batch_size=32).register(trainer)


@pytest.mark.needs_per
@pytest.mark.parametrize("route", ["trainer_replay_buffer", "replay_buffer_trainer_hook", "both"])
def test_priorities_move_however_the_buffer_was_registered(route):
    loss, rb = _loss(), _per_buffer()
    hook = _hook(loss)
    calls = []
    update = rb.update_tensordict_priority
    rb.update_tensordict_priority = lambda td: (calls.append(1), update(td))[1]
    kw = {"replay_buffer": rb} if route != "replay_buffer_trainer_hook" else {}
    trainer = _pendulum_trainer(loss, hook, **kw)
    if route == "trainer_replay_buffer":
        trainer.register_op("batch_process", lambda b: (rb.extend(b.reshape(-1)), b)[1])
        trainer.register_op("process_optim_batch", lambda b: rb.sample())
    else:
        _register_torchrl_buffer_hook(trainer, rb)
    trainer.train()
    assert hook.num_updates == 250
    assert len(calls) == hook.num_updates  # once per step, never twice
    assert _priority_spread(rb) > 0


@pytest.mark.needs_per
def test_a_prioritized_batch_with_no_known_buffer_is_refused_with_the_fix():
    loss, rb = _loss(), _per_buffer()
    rb.extend(_batch(64))
    trainer = _bare_trainer(loss, _hook(loss))
    trainer.register_op("process_optim_batch", lambda b: rb.sample())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        trainer.register_op("post_loss", lambda batch: None)  # a hook that updates no priorities
    with pytest.raises(ValueError, match=r"Trainer\(replay_buffer=rb\)"):
        trainer.optim_steps(_batch())
    with pytest.raises(ValueError, match=r"replay_buffer=rb"):  # a plain loop, too
        _hook(loss).step(rb.sample())


@pytest.mark.needs_per
def test_a_buffer_reading_another_priority_key_is_refused_with_the_fix():
    loss, rb = _loss(), _per_buffer(priority_key="prio")
    rb.extend(_batch(64))
    with pytest.raises(ValueError, match=r"priority_key='td_error'.*set_keys\(priority='prio'\)"):
        _hook(loss, replay_buffer=rb).step(rb.sample())
    loss.set_keys(priority="prio")  # the hook reads the loss's key at each step
    sample = rb.sample()
    _hook(loss, replay_buffer=rb).step(sample)
    assert "prio" in sample.keys() and "td_error" not in sample.keys()


def test_post_loss_hooks_run_once_per_step_on_the_batch_with_its_td_error():
    loss = _loss()
    seen = []
    trainer = _bare_trainer(loss, _hook(loss))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        trainer.register_op("post_loss", lambda batch: seen.append(batch["td_error"].clone()))
    trainer.optim_steps(_batch())
    assert len(seen) == 2 and seen[0].shape == (32,) and (seen[0] > 0).all()


def test_post_optim_and_log_hooks_still_run_around_the_step():
    loss = _loss()
    hook = _hook(loss)
    trainer = _bare_trainer(loss, hook)
    counts = {"post_optim": 0, "post_optim_log": 0}
    trainer.register_op("post_optim", lambda: counts.__setitem__("post_optim", counts["post_optim"] + 1))
    trainer.register_op("post_optim_log", lambda b: counts.__setitem__("post_optim_log", counts["post_optim_log"] + 1))
    trainer.optim_steps(_batch())
    assert counts == {"post_optim": 2, "post_optim_log": 2} and hook.num_updates == 2


# ------------------------------------------------------------------------------------- refusals
def _refusals():
    def optimizer_hook(trainer, loss, hook):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            trainer.register_op("optimizer", OptimizerHook(torch.optim.Adam(loss.parameters())))

    def process_loss(trainer, loss, hook):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            trainer.register_op("process_loss", lambda batch, losses: losses)

    def target_hook(trainer, loss, hook):
        trainer.register_op("post_optim", TargetNetUpdaterHook(SoftUpdate(loss, tau=0.005)))

    def registered_target_hook(trainer, loss, hook):  # TorchRL's own way: it lands at post_steps
        TargetNetUpdaterHook(SoftUpdate(loss, tau=0.005)).register(trainer, "target_net_updater")

    def actor_lr_per_optim_step(trainer, loss, hook):
        LRSchedulerHook(ExponentialLR(hook.actor_optimizer, 0.99), interval="optim").register(trainer)

    def scheduler_stepped_twice(trainer, loss, hook):
        scheduler = hook.add_scheduler(ExponentialLR(hook.critic_optimizer, 0.99))
        LRSchedulerHook(scheduler, interval="batch").register(trainer)

    def other_optimizer(trainer, loss, hook):
        trainer.optimizer = torch.optim.Adam(loss.parameters())

    def other_loss(trainer, loss, hook):
        trainer.loss_module = _loss()

    def other_updater(trainer, loss, hook):
        trainer.target_net_updater = TargetUpdater(loss, tau=0.1)

    return {
        "optimizer hook": (optimizer_hook, r"remove the hook"),
        "process_loss hook": (process_loss, r"TD3Loss subclass"),
        "TargetNetUpdaterHook": (target_hook, r"after every critic step.*do not register it"),
        "TargetNetUpdaterHook.register": (registered_target_hook, r"'post_steps'.*after every collected batch"),
        "actor LRSchedulerHook per optim step": (actor_lr_per_optim_step, r"hook\.add_scheduler\(scheduler\)"),
        "a scheduler added and registered": (scheduler_stepped_twice, r"step twice: keep one"),
        "Trainer optimizer": (other_optimizer, r"pass optimizer=None"),
        "another loss": (other_loss, r"pass the same loss"),
        "another updater": (other_updater, r"pass the same updater or none"),
    }


@pytest.mark.parametrize("case", list(_refusals()))
def test_what_the_step_cannot_honour_is_refused_before_any_update(case):
    setup, match = _refusals()[case]
    loss = _loss()
    hook = _hook(loss)
    trainer = _bare_trainer(loss, hook)
    setup(trainer, loss, hook)
    before = copy.deepcopy(loss.state_dict())
    with pytest.raises(ValueError, match=match):
        trainer.optim_steps(_batch())
    assert hook.num_updates == 0
    for key, value in loss.state_dict().items():
        assert torch.equal(value, before[key]), key


def test_its_own_optimizer_and_updater_on_the_trainer_are_fine():
    loss = _loss()
    hook = _hook(loss)
    trainer = _bare_trainer(loss, hook, optimizer=hook.critic_optimizer, target_net_updater=hook.target_updater)
    trainer.optim_steps(_batch())
    assert hook.num_updates == 2


def test_registering_with_something_other_than_a_trainer_is_refused():
    hook = _hook(_loss())
    with pytest.raises(TypeError, match="learner_backend='local'"):
        hook.register(object())


# ------------------------------------------------------------------------------ cadence of hooks
def _lr(optimizer) -> float:
    return optimizer.param_groups[0]["lr"]


def test_torchrls_registered_target_hook_is_refused_before_it_moves_a_target():
    """TargetNetUpdaterHook(...).register(trainer) would add a target move per batch (131 against 125)."""
    loss = _loss()
    hook = _hook(loss)
    trainer = _pendulum_trainer(loss, hook)
    TargetNetUpdaterHook(SoftUpdate(loss, tau=0.005)).register(trainer, "target_net_updater")
    targets = loss.target_qvalue_network_params.clone()
    with pytest.raises(ValueError, match=r"TargetNetUpdaterHook at 'post_steps'.*do not register it"):
        trainer.train()
    assert hook.num_updates == 0 and (loss.target_qvalue_network_params == targets).all()


def test_schedulers_added_to_the_hook_step_with_their_own_optimizer_in_a_stock_trainer():
    """250 critic updates, 125 actor updates: each scheduler steps as often as its optimizer."""
    loss = _loss()
    hook = _hook(loss)
    hook.add_scheduler(ExponentialLR(hook.critic_optimizer, gamma=0.99))
    hook.add_scheduler(ExponentialLR(hook.actor_optimizer, gamma=0.99))
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=r".*lr_scheduler\.step\(\)")  # "before optimizer.step()"
        _pendulum_trainer(loss, hook).train()
    assert (hook.num_updates, hook.num_actor_updates) == (250, 125)
    assert _lr(hook.critic_optimizer) == pytest.approx(1e-3 * 0.99**250, rel=1e-12)
    assert _lr(hook.actor_optimizer) == pytest.approx(1e-3 * 0.99**125, rel=1e-12)


def test_torchrls_scheduler_hook_on_the_critic_matches_the_hooks_route():
    """post_optim runs once per critic update, so interval='optim' is right for the critic optimizer."""
    lrs = []
    for route in ("hook", "torchrl"):
        loss = _loss()
        hook = _hook(loss)
        scheduler = StepLR(hook.critic_optimizer, step_size=100, gamma=0.5)
        trainer = _pendulum_trainer(loss, hook)
        if route == "hook":
            hook.add_scheduler(scheduler)
        else:
            LRSchedulerHook(scheduler, interval="optim").register(trainer)
        trainer.train()
        lrs.append(_lr(hook.critic_optimizer))
    assert lrs == [2.5e-4, 2.5e-4]  # 250 critic updates: halved at 100 and 200


def test_scheduler_states_resume_with_the_hook_even_when_added_after_loading():
    loss = _loss()
    hook = _hook(loss)
    hook.add_scheduler(StepLR(hook.actor_optimizer, step_size=1, gamma=0.5))
    for _ in range(4):
        hook.step(_batch())
    state = hook.state_dict()
    resumed = _hook(loss)
    resumed.load_state_dict(state)  # as a resumed run does, before the user adds the scheduler
    scheduler = resumed.add_scheduler(StepLR(resumed.actor_optimizer, step_size=1, gamma=0.5))
    assert scheduler.last_epoch == 2 and _lr(resumed.actor_optimizer) == pytest.approx(2.5e-4)
    resumed.step(_batch())
    resumed.step(_batch())
    assert _lr(resumed.actor_optimizer) == pytest.approx(1.25e-4)
    with pytest.raises(ValueError, match="neither the hook's critic_optimizer nor its actor_optimizer"):
        resumed.add_scheduler(StepLR(torch.optim.SGD(loss.parameters(), lr=1.0), step_size=1))
    with pytest.raises(ValueError, match="already added"):
        resumed.add_scheduler(scheduler)


def test_a_scheduler_that_steps_on_a_metric_is_refused():
    hook = _hook(_loss())
    with pytest.raises(ValueError, match="ReduceLROnPlateau steps on a metric the hook does not have"):
        hook.add_scheduler(ReduceLROnPlateau(hook.critic_optimizer))
    assert hook.critic_schedulers == []
