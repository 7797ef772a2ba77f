"""LeanAdam: the same numbers as stock fused Adam on its short path and on every fallback."""

import copy
import io

import pytest
import torch

from td3_rl._fast.denormal import _gnu_openmp, set_flush_denormal
from td3_rl._fast.optim import LeanAdam


def _pair(**kw):
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(5, 7), torch.nn.ReLU(), torch.nn.Linear(7, 1))
    ref = copy.deepcopy(net)
    return (
        net,
        LeanAdam(net.parameters(), lr=1e-2, **kw),
        ref,
        torch.optim.Adam(ref.parameters(), lr=1e-2, fused=True, **kw),
    )


def _step(net, opt, x):
    opt.zero_grad()
    net(x).pow(2).mean().backward()
    opt.step()


@pytest.mark.parametrize("kw", [{}, {"weight_decay": 0.01}, {"betas": (0.5, 0.9), "eps": 1e-6}])
def test_bit_identical_to_fused_adam_with_scheduler_and_reload(kw):
    net, opt, ref, ref_opt = _pair(**kw)
    sched, ref_sched = (torch.optim.lr_scheduler.StepLR(o, 3, 0.5) for o in (opt, ref_opt))
    for i in range(9):
        x = torch.randn(16, 5)
        _step(net, opt, x), _step(ref, ref_opt, x)
        sched.step(), ref_sched.step()
        if i == 4:  # a reload swaps the state tensors: the cached lists must follow
            opt.load_state_dict(copy.deepcopy(opt.state_dict()))
        if i == 6:  # through a file too: the step counts are views into one tensor
            buf = io.BytesIO()
            torch.save(opt.state_dict(), buf)
            buf.seek(0)
            opt.load_state_dict(torch.load(buf))
    assert all(torch.equal(a, b) for a, b in zip(net.parameters(), ref.parameters()))
    assert _steps(opt) == _steps(ref_opt) == [9.0] * 4
    assert opt.param_groups[0]["lr"] == ref_opt.param_groups[0]["lr"]


def test_stock_steps_between_short_path_steps_keep_the_numbers():
    # profile_train.py --interleave-adam alternates the two paths on one optimizer's state.
    net, opt, ref, ref_opt = _pair()
    stock = torch.optim.Adam.step.__get__(opt)  # _pair built an Adam: torch wrapped its step
    for i in range(8):
        x = torch.randn(16, 5)
        opt.zero_grad()
        net(x).pow(2).mean().backward()
        (opt.step if i % 2 == 0 else stock)()
        _step(ref, ref_opt, x)
    assert all(torch.equal(a, b) for a, b in zip(net.parameters(), ref.parameters()))
    assert _steps(opt) == _steps(ref_opt) == [8.0] * 4


def test_falls_back_when_a_gradient_is_missing_and_when_hooked():
    net, opt, ref, ref_opt = _pair()
    calls = []
    for i in range(6):
        x = torch.randn(16, 5)
        if i == 2:  # the last layer gets no gradient on this step
            for n, o in ((net, opt), (ref, ref_opt)):
                o.zero_grad()
                n[0](x).pow(2).mean().backward()
                o.step()
            continue
        if i == 4:
            opt.register_step_post_hook(lambda *a: calls.append(1))
        _step(net, opt, x), _step(ref, ref_opt, x)
    assert all(torch.equal(a, b) for a, b in zip(net.parameters(), ref.parameters()))
    assert _steps(opt) == _steps(ref_opt) == [6.0, 6.0, 5.0, 5.0]  # the last layer skipped a step
    assert calls == [1, 1]  # a hook runs once per step


def _steps(opt) -> list[float]:
    return [float(s["step"]) for s in opt.state_dict()["state"].values()]


def test_zero_grad_clears_every_gradient_before_and_after_the_lists_exist():
    net, opt, _, _ = _pair()
    x = torch.randn(16, 5)
    for set_to_none in (True, True, False, True):  # the first runs before any step built the lists
        net(x).pow(2).mean().backward()
        opt.zero_grad(set_to_none=set_to_none)
        if set_to_none:
            assert all(p.grad is None for p in net.parameters())
        else:
            assert all(p.grad is not None and not p.grad.any() for p in net.parameters())
        _step(net, opt, x)
    opt.add_param_group({"params": [torch.nn.Parameter(torch.ones(2))]})  # drops the cached lists
    extra = opt.param_groups[1]["params"][0]
    extra.grad = torch.ones(2)
    opt.zero_grad()
    assert extra.grad is None


def test_closure_and_amsgrad_use_the_stock_step():
    net, opt, ref, ref_opt = _pair(amsgrad=True)
    x = torch.randn(16, 5)
    for _ in range(3):
        _step(net, opt, x), _step(ref, ref_opt, x)
    assert all(torch.equal(a, b) for a, b in zip(net.parameters(), ref.parameters()))
    opt.zero_grad()
    loss = opt.step(lambda: net(x).pow(2).mean().backward() or 1.5)
    assert loss == 1.5


def _adam_with_dead_units(flush: bool, steps: int = 900) -> tuple[torch.Tensor, torch.Tensor]:
    """Adam on a weight whose second half stops getting gradient (an inactive unit)."""
    torch.manual_seed(0)
    w = torch.nn.Parameter(torch.randn(64, 64))
    opt = LeanAdam([w], lr=1e-3)
    set_flush_denormal(flush)
    try:
        for i in range(steps):
            g = torch.randn_like(w)
            if i >= 50:
                g[32:] = 0.0  # exp_avg of these entries decays by 0.9 per step
            w.grad = g
            opt.step()
    finally:
        set_flush_denormal(False)
    return w.detach().clone(), opt.state[w]["exp_avg"].clone()


def _subnormals(t: torch.Tensor) -> int:
    return int(((t != 0) & (t.abs() < torch.finfo(torch.float32).tiny)).sum())


@pytest.mark.parametrize("threads", [1, 2])
def test_flushing_subnormals_changes_no_weight(threads):
    """TD3Config.flush_denormal's premise: the Adam moments that go subnormal move no weight.

    The plain run goes first, so torch's OpenMP workers exist before flushing is
    turned on: ``torch.set_flush_denormal`` alone would miss them (the fused Adam
    kernel gives the dead half of the weight to the second thread).
    """
    if not torch.set_flush_denormal(False):
        pytest.skip("this CPU cannot flush subnormals")
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        w_plain, m_plain = _adam_with_dead_units(flush=False)
        w_flush, m_flush = _adam_with_dead_units(flush=True)
    finally:
        torch.set_num_threads(before)
    assert _subnormals(m_plain) > 100  # the case arises (0.9**850 ≈ 1e-39)...
    assert _subnormals(m_flush) == 0  # ...flushing zeroes it on every thread...
    assert torch.equal(w_plain, w_flush)  # ...and every weight comes out bit-identical


def test_set_flush_denormal_reaches_the_openmp_team():
    if not torch.set_flush_denormal(False):
        pytest.skip("this CPU cannot flush subnormals")
    if _gnu_openmp() is None:
        pytest.skip("torch does not run on GNU OpenMP here")
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        torch.ones(1 << 20).sum()  # start the team without flushing
        assert set_flush_denormal(True) == 2
        assert set_flush_denormal(False) == 2
    finally:
        torch.set_num_threads(before)
