"""Tiny float64 problems for checking the maths against dense references."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import pytest
import torch

from agent_node.policy import FactoredPolicy, flat_params

N_HEADS, N_ACTIONS, OBS_DIM = 3, 5, 4


@contextmanager
def default_dtype(dtype: torch.dtype) -> Iterator[None]:
    """torch's default dtype set to `dtype` inside the block, restored after it."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(previous)


@pytest.fixture(autouse=True)
def _float64():
    with default_dtype(torch.float64):
        yield


def tiny_problem(seed: int = 0, n_samples: int = 24, hidden: tuple[int, ...] = (6,)):
    """A random tiny factored policy with samples: (policy, θ, obs (M, 4), actions (M, 3))."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    policy = FactoredPolicy(OBS_DIM, N_HEADS, N_ACTIONS, hidden).double()
    obs = torch.randn(n_samples, OBS_DIM, generator=gen)
    actions = torch.randint(0, N_ACTIONS, (n_samples, N_HEADS), generator=gen)
    return policy, flat_params(policy), obs, actions


def bisect_multiplier(x_of, h, max_kl):
    """The dense reference for problem (28): the λ ≥ 0 with ½x(λ)ᵀHx(λ) = δ' by bisection (or 0
    when x(0) is inside), for a callable x(λ) that solves the KKT system densely: (x, λ)."""

    def kl_of(lam):
        x = x_of(lam)
        return float(0.5 * x @ h @ x)

    if kl_of(0.0) <= max_kl:
        return x_of(0.0), 0.0
    lo, hi = 0.0, 1.0
    for _ in range(200):  # bounded: the KL falls as λ grows, 2^200 is past any test's scale
        if kl_of(hi) <= max_kl:
            break
        hi *= 2
    assert kl_of(hi) <= max_kl, "no λ up to 2^200 brings the KL inside the bound"
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if kl_of(mid) > max_kl else (lo, mid)
    return x_of(hi), hi
