"""What a link message tells its reader (docs/security.md, "What the link ratios reveal"): with
the default per-sample copies, the copy rows of an agent's first message are its own centred,
scaled advantages over (|E(q)|·β), and with them its term of the secure sum; with network heads
they are the step's linearised log-ratios instead."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from agent_node.log_ratio import linearised_log_ratios
from agent_node.steps import pooled_scale
from topology import build, incidence_sign, incident_edges

from .conftest import default_dtype
from .test_fast_paths import prepared


@pytest.fixture(autouse=True)
def _float32():
    with default_dtype(torch.float32):
        yield


def first_message(agent, other_heads: str):
    """Agent 0's first message on link (0, 1), and its learner."""
    graph = build("ring", 3)
    upd = dataclasses.replace(agent.update_cfg, other_heads=other_heads)
    learner = agent.learner(incident_edges(graph, agent.q), upd)
    return learner.activate((0, 1)), learner


def test_the_copy_rows_of_a_first_message_are_the_sender_s_scaled_advantages():
    cfg, agents = prepared(3)
    sender = agents[0]
    assert sender.update_cfg.other_heads == "copies"  # the default this page is about
    r, learner = first_message(sender, "copies")
    links, beta = len(learner.links), learner.cfg.beta
    # what the reader computes: the sign of the link is public, |E(0)| and β are in the config
    seen = r[1:] * incidence_sign((0, 1), 0) * links * beta
    adv = learner.adv.to(seen.dtype)
    for row in seen:
        torch.testing.assert_close(row, adv, rtol=1e-6, atol=1e-6)
    # and the sender's term of the secure sum, with the pooled scale its total makes public
    sums = [a.prepare() for a in prepared(3)[1]]
    scale = pooled_scale(sums, cfg.samples)
    recovered = float((seen[0].double() * scale).pow(2).sum())
    assert recovered == pytest.approx(sums[0], rel=1e-4)
    assert recovered != pytest.approx(sums[1], rel=1e-2)  # the reference can tell them apart


def test_with_network_heads_the_other_rows_are_the_step_s_linearised_log_ratios():
    _, agents = prepared(3)
    r, learner = first_message(agents[0], "network")
    links, beta = len(learner.links), learner.cfg.beta
    seen = r[1:] * incidence_sign((0, 1), 0) * links * beta
    adv = learner.adv.to(seen.dtype)
    for row in seen:
        assert not torch.allclose(row, adv, rtol=1e-2, atol=1e-2)
    # they are Jⁿ(θ − θ_old) of the agent's copy of head n: a projection of its advantages
    # through the network, as the paper's algorithm sends (by autograd's JVP, independently)
    linear = linearised_log_ratios(
        learner.policy,
        learner.theta_old,
        learner.obs,
        learner.actions,
        learner.theta - learner.theta_old,
        closed_form=False,
    )
    torch.testing.assert_close(r * incidence_sign((0, 1), 0), linear, rtol=1e-3, atol=1e-6)
