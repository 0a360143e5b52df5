"""The critic fit by hand (agent_node/critic_fit.py) against autograd and torch.optim.Adam:
bit-identical gradients, optimizer states and fitted critics, in float32 (the runs) and float64."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from torch import nn

from agent_node.agent import Agent
from agent_node.critic_fit import adam_step, linear_layers, value_loss_and_grads
from agent_node.policy import Critic
from run_contract.hyperparameters import CriticConfig, NetworkConfig, UpdateConfig

from .conftest import default_dtype

DTYPES = [torch.float32, torch.float64]


def autograd_loss_and_grads(critic: Critic, obs, targets):
    """The reference: the loss as the fit wrote it before, differentiated by autograd."""
    critic.zero_grad()
    loss = 0.5 * (critic(obs) - targets).pow(2).mean()
    loss.backward()
    return loss.detach(), [p.grad.clone() for p in critic.parameters()]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("hidden", [(), (7,), (128, 128), (5, 4, 3)])
@pytest.mark.parametrize("m", [1, 13, 64])
def test_loss_and_gradients_equal_autograds(dtype, hidden, m):
    with default_dtype(dtype):
        torch.manual_seed(len(hidden) + m)
        critic = Critic(6, hidden)
        obs, targets = torch.randn(m, 6), 5 * torch.randn(m)
        ref_loss, ref_grads = autograd_loss_and_grads(critic, obs, targets)
        with torch.no_grad():
            loss, grads = value_loss_and_grads(linear_layers(critic.body), obs, targets)
    assert loss.dtype == dtype and torch.equal(loss, ref_loss)
    assert len(grads) == len(ref_grads) == 2 * (len(hidden) + 1)
    for g, ref in zip(grads, ref_grads, strict=True):
        assert g.shape == ref.shape and torch.equal(g, ref)
    assert any(g.abs().sum() > 0 for g in grads)


@pytest.mark.parametrize("dtype", DTYPES)
def test_adam_step_equals_torch_adam_across_a_state_reload(dtype):
    with default_dtype(dtype):
        torch.manual_seed(0)
        ours, ref = Critic(6, (16, 8)), None
        ref = copy.deepcopy(ours)
        opt_ours = torch.optim.Adam(ours.parameters(), lr=1e-2)
        opt_ref = torch.optim.Adam(ref.parameters(), lr=1e-2)
        params = list(ours.parameters())
        gen = torch.Generator().manual_seed(1)
        for step in range(40):
            # gradients over five orders of magnitude, so eps and the bias corrections matter
            grads = [torch.randn(p.shape, generator=gen) * 10.0 ** (step % 5 - 3) for p in params]
            adam_step(opt_ours, params, grads)
            for p, g in zip(ref.parameters(), grads, strict=True):
                p.grad = g.clone()
            opt_ref.step()
            if step == 19:  # as a resumed run does: the state comes back from a checkpoint
                state = copy.deepcopy(opt_ours.state_dict())
                opt_ours = torch.optim.Adam(ours.parameters(), lr=1e-2)
                opt_ours.load_state_dict(state)
    for p, r in zip(ours.parameters(), ref.parameters(), strict=True):
        assert torch.equal(p, r)
    mine, theirs = opt_ours.state_dict(), opt_ref.state_dict()
    assert mine["param_groups"] == theirs["param_groups"]
    for k, s in theirs["state"].items():
        assert set(mine["state"][k]) == set(s)
        for name, value in s.items():
            assert mine["state"][k][name].dtype == value.dtype
            assert torch.equal(mine["state"][k][name], value)
        assert s["step"].item() == 40


@pytest.mark.parametrize(
    "built, fitted", [(torch.float64, torch.float32), (torch.float32, torch.float64)]
)
def test_a_critic_is_differentiated_in_its_own_dtype_whatever_the_default(built, fitted):
    with default_dtype(built):
        torch.manual_seed(4)
        critic = Critic(5, (9,))
        obs, targets = torch.randn(13, 5), torch.randn(13)
    with default_dtype(fitted):
        ref_loss, ref_grads = autograd_loss_and_grads(critic, obs, targets)
        with torch.no_grad():
            loss, grads = value_loss_and_grads(linear_layers(critic.body), obs, targets)
    assert loss.dtype == built and torch.equal(loss, ref_loss)
    assert all(torch.equal(g, r) for g, r in zip(grads, ref_grads, strict=True))


def test_adam_step_keeps_each_parameters_own_step_count():
    """A state whose parameters are at different steps (torch.optim allows it): each bias
    correction uses the parameter's own count, as Adam.step() does."""
    torch.manual_seed(5)
    ours = Critic(4, (6,))
    ref = copy.deepcopy(ours)
    opts = [torch.optim.Adam(m.parameters(), lr=1e-2) for m in (ours, ref)]
    params = list(ours.parameters())
    for opt, module in zip(opts, (ours, ref), strict=True):
        for k, p in enumerate(module.parameters()):
            opt.state[p] = {
                "step": torch.tensor(float(3 + 5 * k)),
                "exp_avg": torch.full_like(p, 0.01 * (k + 1)),
                "exp_avg_sq": torch.full_like(p, 1e-4 * (k + 1)),
            }
    grads = [torch.randn(p.shape) for p in params]
    adam_step(opts[0], params, grads)
    for p, g in zip(ref.parameters(), grads, strict=True):
        p.grad = g.clone()
    opts[1].step()
    for p, r in zip(ours.parameters(), ref.parameters(), strict=True):
        assert torch.equal(p, r)


def test_a_refused_step_changes_nothing():
    critic = Critic(3, (4,))
    params = list(critic.parameters())
    opt = torch.optim.Adam(params)
    adam_step(opt, params, [torch.ones_like(p) for p in params])
    del opt.state[params[0]]["exp_avg_sq"]  # a state that cannot be Adam's
    before = copy.deepcopy(opt.state_dict()), [p.clone() for p in params]
    with pytest.raises(ValueError, match="state"):
        adam_step(opt, params, [torch.ones_like(p) for p in params])
    after = opt.state_dict()
    for k, s in before[0]["state"].items():
        assert all(torch.equal(v, after["state"][k][name]) for name, v in s.items())
    assert all(torch.equal(p, b) for p, b in zip(params, before[1], strict=True))
    with pytest.raises(ValueError, match="gradient"):
        adam_step(torch.optim.Adam(params), params, [torch.ones(2)] * len(params))
    with pytest.raises(ValueError, match="numbers"):
        adam_step(
            torch.optim.Adam(params, lr=torch.tensor(0.1)),
            params,
            [torch.ones_like(p) for p in params],
        )


def test_bad_samples_are_refused():
    critic = Critic(3, (4,))
    layers = linear_layers(critic.body)
    with pytest.raises(ValueError, match="targets"):
        value_loss_and_grads(layers, torch.randn(5, 3), torch.randn(5, 1))
    with pytest.raises(ValueError, match="dtype"):
        value_loss_and_grads(layers, torch.randn(5, 3), torch.randn(5, dtype=torch.float32))


def autograd_fit(agent: Agent) -> float:
    """Agent.fit_critic as it was written with autograd and optimizer.step()."""
    cfg, batch = agent.critic_cfg, agent._batch
    obs, targets = batch["critic_obs"], batch["targets"]
    n = obs.shape[0]
    for _ in range(cfg.epochs):
        order = torch.randperm(n, generator=agent.critic_gen)
        total = 0.0
        for start in range(0, n, cfg.minibatch):
            idx = order[start : start + cfg.minibatch]
            loss = 0.5 * (agent.critic(obs[idx]) - targets[idx]).pow(2).mean()
            agent.optimizer.zero_grad()
            loss.backward()
            agent.optimizer.step()
            total += loss.item() * idx.numel()
    return total / n


@pytest.mark.parametrize(
    "dtype, epochs, minibatch",
    [(torch.float32, 2, 24), (torch.float64, 2, 24), (torch.float32, 1, 500)],
)
def test_fit_critic_equals_the_autograd_fit_over_two_iterations(dtype, epochs, minibatch):
    """float32 as the runs fit; one minibatch larger than the batch is one step of it all."""
    with default_dtype(dtype):
        agent = Agent(
            "matrpo", 0, 9, 3, 5, UpdateConfig(), CriticConfig(epochs=epochs, minibatch=minibatch),
            NetworkConfig(hidden=(32, 32)),
        )  # fmt: skip
        ref = copy.deepcopy(agent)
        gen = torch.Generator().manual_seed(2)
        before = [p.clone() for p in agent.critic.parameters()]
        for _ in range(2):  # the second starts from the first's optimizer state
            obs, targets = torch.randn(100, 9, generator=gen), 3 * torch.randn(100, generator=gen)
            for a in (agent, ref):
                a._batch = {"critic_obs": obs, "targets": targets}
            loss = agent.fit_critic()
            assert loss == autograd_fit(ref) and agent.stats["critic/loss"] == loss
    for p, r, b in zip(agent.critic.parameters(), ref.critic.parameters(), before, strict=True):
        assert torch.equal(p, r) and not torch.equal(p, b)
    mine, theirs = agent.optimizer.state_dict()["state"], ref.optimizer.state_dict()["state"]
    for k, s in theirs.items():
        for name, value in s.items():
            assert torch.equal(mine[k][name], value)
    assert torch.equal(agent.critic_gen.get_state(), ref.critic_gen.get_state())


def test_no_epochs_fit_nothing():
    with default_dtype(torch.float32):
        agent = Agent("matrpo", 0, 4, 3, 5, UpdateConfig(), CriticConfig(epochs=0),
                      NetworkConfig(hidden=(8,)))  # fmt: skip
        before = [p.clone() for p in agent.critic.parameters()]
        agent._batch = {"critic_obs": torch.randn(10, 4), "targets": torch.randn(10)}
        assert math.isnan(agent.fit_critic())
    assert all(torch.equal(p, b) for p, b in zip(agent.critic.parameters(), before, strict=True))
    assert not agent.optimizer.state


def test_other_networks_and_optimizers_are_refused():
    with pytest.raises(TypeError, match="SELU"):
        linear_layers(nn.Sequential(nn.Linear(3, 4), nn.Tanh(), nn.Linear(4, 1)))
    with pytest.raises(TypeError):
        linear_layers(nn.Sequential(nn.Linear(3, 2)))  # two outputs: not a value
    with pytest.raises(TypeError):
        linear_layers(nn.Sequential(nn.Linear(3, 4), nn.SELU()))
    critic = Critic(3, (4,))
    params = list(critic.parameters())
    grads = [torch.zeros_like(p) for p in params]
    for options in ({"amsgrad": True}, {"weight_decay": 0.1}, {"maximize": True}):
        with pytest.raises(ValueError, match=next(iter(options))):
            adam_step(torch.optim.Adam(params, **options), params, grads)
    with pytest.raises(ValueError, match="parameter group"):
        adam_step(torch.optim.Adam(params), params[::-1], grads[::-1])
    with pytest.raises(ValueError, match="parameter group"):
        adam_step(torch.optim.Adam(params), params[:2], grads[:2])
