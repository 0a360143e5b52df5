"""The experiment runner: CSV rows equal direct in-process runs; bands are Student t intervals."""

from __future__ import annotations

import csv
import dataclasses
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from agent_node.inprocess import train_inprocess
from agent_node.steps import make_learners
from matrpo.experiments import (
    FIELDS,
    confidence_band,
    configs,
    final_returns,
    main,
    paper_update,
    parse_args,
    summary,
)
from run_contract.config import RunConfig

ARGS = [
    "--methods",
    "matrpo",
    "independent",
    "--seeds",
    "0",
    "1",
    "--iterations",
    "2",
    "--episodes",
    "2",
    "--steps",
    "10",
    "--admm-activations",
    "2",
    "--hidden",
    "8",
    "--jobs",
    "2",
]


def rolled_out(cfg: RunConfig, make=make_learners) -> list:
    """The learners `make` builds from `cfg`, after one rollout of iteration 0."""
    from agent_node import inprocess
    from env_server import BatchedEnv

    env = BatchedEnv(cfg.task, cfg.episodes, cfg.seed, **cfg.env_kwargs())
    agents = make(cfg)
    inprocess.rollout(cfg, env, agents, 0)
    return agents


def test_runner_writes_rows_equal_to_direct_runs_and_a_plot(tmp_path):
    assert main([*ARGS, "--out", str(tmp_path)]) == 0
    with (tmp_path / "returns.csv").open() as f:
        reader = csv.DictReader(f)
        assert reader.fieldnames == FIELDS
        rows = list(reader)
    assert len(rows) == 3 * 2 * 2  # (two methods + random) × two seeds × two iterations
    for method, cfg in configs(parse_args([*ARGS, "--out", str(tmp_path)])):
        assert method == cfg.mode
        direct = []
        agents = train_inprocess(cfg, lambda r, out=direct: out.append(r))
        mine = [r for r in rows if r["method"] == cfg.mode and int(r["seed"]) == cfg.seed]
        logged = [float(r["team_return"]) for r in mine]
        assert logged == pytest.approx([r.team_return for r in direct], rel=1e-9)
        # the diagnostics are the learners' own metrics, averaged over agents
        for r, d in zip(mine, direct, strict=True):
            kls = [m["trpo/kl"] for m in d.agent_metrics]
            assert float(r["kl"]) == pytest.approx(np.mean(kls), rel=1e-6)
            if cfg.mode == "matrpo":
                res = [m["admm/residual_last"] for m in d.agent_metrics]
                assert float(r["admm_residual"]) == pytest.approx(np.mean(res), rel=1e-6)
            else:
                assert r["admm_residual"] == ""
        # every run leaves a run directory with the trained parameters (matrpo-render's layout)
        saved = tmp_path / "runs" / f"{cfg.mode}_seed{cfg.seed}"
        assert RunConfig.load(saved / "config.json") == cfg
        for agent in agents:
            state = torch.load(saved / f"agent_{agent.q}" / "checkpoint.pt", weights_only=True)
            assert state["iteration"] == cfg.iterations
            for name, value in agent.policy.state_dict().items():
                assert torch.equal(state["policy"][name], value), (cfg.mode, agent.q, name)
    random_rows = [r for r in rows if r["method"] == "random"]
    assert len(random_rows) == 4 and all(float(r["team_return"]) < 0 for r in random_rows)
    assert (tmp_path / "learning_curves.png").stat().st_size > 10_000
    commands = (tmp_path / "commands.txt").read_text()
    assert "matrpo-experiment" in commands
    assert f"code: {expected_code_version()}" in commands
    assert "MATRPO closes" not in (tmp_path / "summary.txt").read_text()  # no centralized run


def expected_code_version() -> str:
    """The checkout's HEAD by git itself (with the suffix when tracked source differs), or the
    installed version where the tests do not run from a git checkout."""
    root = Path(__file__).resolve().parents[2]
    if not (root / ".git").exists():
        return "matrpo-bus "
    head = subprocess.run(
        ["git", "-C", str(root), "log", "-1", "--format=%h", "--abbrev=12"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    diff = subprocess.run(
        ["git", "-C", str(root), "diff", "HEAD", "--quiet", "--", ".", ":!results"], check=False
    )
    return head if diff.returncode == 0 else f"{head} with local changes"


def test_final_returns_and_gap():
    rows = []
    for method, level in (("random", -10.0), ("centralized", -2.0), ("matrpo", -4.0)):
        for seed in ("0", "1"):
            for k in range(20):
                value = level + (float(seed) if k >= 18 else 100.0)  # only the last 10% count
                rows.append(
                    {"method": method, "seed": seed, "iteration": str(k), "team_return": str(value)}
                )
    final = final_returns(rows)
    assert final["matrpo"][0] == pytest.approx(-3.5)
    assert final["random"][0] == pytest.approx(-9.5)
    assert "MATRPO closes 75.0% of the random → centralized gap" in summary(rows)
    # centralized no better than random: no gap to share, and a summary all the same
    flat = [r for r in rows if r["method"] != "centralized"]
    flat += [dict(r, method="centralized") for r in rows if r["method"] == "random"]
    assert "MATRPO closes n/a (no gap) of the random → centralized gap" in summary(flat)


def test_confidence_band_is_the_student_t_interval():
    values = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 9.0]])
    mean, half = confidence_band(values)
    t_975_2dof = 4.302652729911275  # from tables
    assert mean == pytest.approx([3.0, 5.0])
    assert half == pytest.approx(t_975_2dof * values.std(0, ddof=1) / np.sqrt(3))
    assert confidence_band(values[:1])[1] == pytest.approx([0.0, 0.0])


def test_paper_defaults_follow_table_one():
    nav3 = paper_update(RunConfig(task="navigation", n_agents=3))
    assert (nav3.update.max_kl, nav3.update.admm_activations, nav3.update.beta) == (0.003, 100, 1)
    tr = paper_update(RunConfig(task="treasure", hunters=6, banks=2))
    assert (tr.update.max_kl, tr.update.admm_activations, tr.update.beta) == (0.001, 200, 5)
    odd = RunConfig(task="navigation", n_agents=4)
    assert paper_update(odd) == odd and dataclasses.is_dataclass(odd)


def test_command_line_overrides_replace_table_one_values(tmp_path):
    base = [*ARGS, "--out", str(tmp_path)]
    (plain,) = {c.update for _, c in configs(parse_args(base))}
    assert (plain.admm_activations, plain.beta, plain.max_kl) == (2, 1.0, 0.003)
    flags = ["--beta", "2.5", "--max-kl", "0.01", "--cg-recycle", "7"]
    over = [c for _, c in configs(parse_args([*base, *flags]))]
    assert {
        (c.update.admm_activations, c.update.beta, c.update.max_kl, c.update.cg_recycle)
        for c in over
    } == {(2, 2.5, 0.01, 7)}


def test_team_advantage_reference_steps_every_agent_on_the_sum_of_advantages():
    from agent_node import inprocess
    from agent_node.advantages import common_scale

    cfg = RunConfig(mode="independent", iterations=1, episodes=3, steps=10)
    cfg = dataclasses.replace(cfg, network=dataclasses.replace(cfg.network, hidden=(8,)))

    ref = rolled_out(cfg)
    inprocess.update_with_team_advantage(cfg, ref, 0)
    # by hand: own GAE, one pooled scale, the sum over agents, then each agent's plain TRPO step
    hand = rolled_out(cfg)
    sums = [a.prepare() for a in hand]
    scale = common_scale(sum(sums), cfg.samples * len(hand))
    advs = [a.batch_advantages() / scale for a in hand]
    for a in hand:
        a.replace_advantages(torch.stack(advs).sum(0))
        a.fit_critic()
        a.trpo_update()
    own = rolled_out(cfg)
    inprocess.update_agents(cfg, own, 0)  # independent TRPO on own advantages
    for r, h, o in zip(ref, hand, own, strict=True):
        assert torch.equal(r.theta, h.theta)
        assert not torch.allclose(r.theta, o.theta)  # the team advantage changed the step
    with pytest.raises(ValueError):
        inprocess.update_with_team_advantage(dataclasses.replace(cfg, mode="matrpo"), ref, 0)


def test_one_region_steps_the_agents_as_one_product_policy_against_a_dense_reference():
    """update_with_one_region against the product policy's TRPO step computed densely: its
    surrogate's gradient and its KL's Hessian (the Fisher) by autograd over all the agents'
    parameters at once, the natural gradient by a dense solve, the line search by hand."""
    import math

    from agent_node import inprocess
    from agent_node.advantages import common_scale
    from agent_node.policy import head_log_probs, head_params

    cfg = RunConfig(mode="independent", iterations=1, episodes=2, steps=10)
    cfg = dataclasses.replace(
        cfg,
        network=dataclasses.replace(cfg.network, hidden=(4,)),
        # the whole batch in the Fisher and CG run to convergence: the dense solve's answer
        update=dataclasses.replace(cfg.update, fisher_stride=1, cg_iters=500, cg_tol=1e-9),
    )

    ref = rolled_out(cfg)
    inprocess.update_with_one_region(cfg, ref, 0)

    hand = rolled_out(cfg)
    sums = [a.prepare() for a in hand]
    scale = common_scale(sum(sums), cfg.samples * len(hand))
    team = torch.stack([a.batch_advantages() / scale for a in hand]).sum(0)
    samples = [(a._batch["obs"], a._batch["actions"]) for a in hand]  # what each policy saw
    sizes = [a.theta.numel() for a in hand]
    theta0 = torch.cat([a.theta for a in hand]).double()

    def joint_logp(theta):
        parts = theta.float().split(sizes)
        return sum(
            head_log_probs(a.policy, t, o, act).sum(0)
            for a, t, (o, act) in zip(hand, parts, samples, strict=True)
        )

    logits_old = [
        torch.log_softmax(head_params(a.policy, a.theta, o), -1).detach()
        for a, (o, _) in zip(hand, samples, strict=True)
    ]

    def joint_kl(theta):  # Σ_q (1/M) Σ_m Σ_heads KL(π_old ‖ π)
        parts = theta.float().split(sizes)
        total = 0.0
        for a, t, (o, _), old in zip(hand, parts, samples, logits_old, strict=True):
            new = torch.log_softmax(head_params(a.policy, t, o), -1)
            total = total + (old.exp() * (old - new)).sum(-1).sum(-1).mean()
        return total

    logp0 = joint_logp(theta0).detach()

    def surrogate(theta):
        return (torch.exp(joint_logp(theta) - logp0) * team).mean()

    grad = torch.autograd.functional.jacobian(surrogate, theta0).double()
    fisher = torch.autograd.functional.hessian(joint_kl, theta0).double()
    fisher += cfg.update.cg_damping * torch.eye(theta0.numel(), dtype=torch.float64)
    nat = torch.linalg.solve(fisher, grad)
    max_kl = cfg.update.max_kl
    full = math.sqrt(2 * max_kl / float(nat @ fisher @ nat)) * nat
    base, fraction = float(surrogate(theta0)), 1.0
    for _ in range(cfg.update.line_search_backtracks):
        candidate = theta0 + fraction * full
        if float(joint_kl(candidate)) <= max_kl and float(surrogate(candidate)) > base:
            break
        fraction *= cfg.update.line_search_shrink
    else:
        raise AssertionError("the dense reference found no step: pick another seed")

    got = torch.cat([a.theta for a in ref]).double()
    assert [a.stats["trpo/step_fraction"] for a in ref] == [fraction] * len(ref)
    assert torch.allclose(got - theta0, fraction * full, rtol=1e-3, atol=1e-6)
    kls = [a.stats["trpo/kl"] for a in ref]  # each agent's share of the one bound
    assert sum(kls) <= max_kl and all(0 < k < max_kl for k in kls)
    assert sum(kls) == pytest.approx(float(joint_kl(got)), rel=1e-3)
    # team_advantage steps each agent to its own bound: a different step
    own = rolled_out(cfg)
    inprocess.update_with_team_advantage(cfg, own, 0)
    assert not torch.allclose(torch.cat([a.theta for a in own]).double(), got, atol=1e-6)
    with pytest.raises(ValueError):
        inprocess.update_with_one_region(dataclasses.replace(cfg, mode="matrpo"), ref, 0)


def test_team_advantage_method_is_labelled_and_runs_independent_agents(tmp_path):
    args = parse_args([*ARGS[:1], "team_advantage", *ARGS[3:], "--out", str(tmp_path)])
    assert [(m, c.mode) for m, c in configs(args)] == [("team_advantage", "independent")] * 2
    one_seed = [*ARGS[:1], "team_advantage", "--seeds", "0", *ARGS[6:]]
    assert main([*one_seed, "--out", str(tmp_path)]) == 0
    rows = list(csv.DictReader((tmp_path / "returns.csv").open()))
    assert {r["method"] for r in rows} == {"team_advantage", "random"} and len(rows) == 4


def test_one_region_method_is_labelled_and_runs_independent_agents(tmp_path):
    args = parse_args([*ARGS[:1], "one_region", *ARGS[3:], "--out", str(tmp_path)])
    assert [(m, c.mode) for m, c in configs(args)] == [("one_region", "independent")] * 2
    one_seed = [*ARGS[:1], "one_region", "--seeds", "0", *ARGS[6:]]
    assert main([*one_seed, "--out", str(tmp_path)]) == 0
    rows = list(csv.DictReader((tmp_path / "returns.csv").open()))
    assert {r["method"] for r in rows} == {"one_region", "random"} and len(rows) == 4
    assert all(float(r["kl"]) > 0 for r in rows if r["method"] == "one_region")


def test_agent_critics_reference_steps_the_central_policy_on_the_sum_of_agent_advantages():
    """The centralized learner acts for the team and steps on Σ_q Â^q from agent q's own
    critic (own observation, own reward)."""
    from agent_node import inprocess
    from agent_node.advantages import common_scale

    cfg = RunConfig(mode="centralized", iterations=1, episodes=3, steps=10)
    cfg = dataclasses.replace(cfg, network=dataclasses.replace(cfg.network, hidden=(8,)))

    ref = rolled_out(cfg, inprocess.agent_critic_learners)
    assert [a.role for a in ref] == ["independent"] * cfg.agents + ["centralized"]
    # every learner recorded the central learner's actions: the same as a centralized run's
    (plain,) = rolled_out(cfg, make_learners)
    assert torch.equal(
        torch.from_numpy(np.stack(plain.rollout.actions)),
        torch.from_numpy(np.stack(ref[-1].rollout.actions)),
    )
    for critic in ref[:-1]:
        assert np.array_equal(np.stack(critic.rollout.actions), np.stack(plain.rollout.actions))
    inprocess.update_with_agent_critics(cfg, ref, 0)
    # by hand: each agent's own GAE, summed, scaled by the sum's own std; every critic fitted
    hand = rolled_out(cfg, inprocess.agent_critic_learners)
    *critics, central = hand
    central.prepare()
    for c in critics:
        c.prepare()
    team = torch.stack([c.batch_advantages() for c in critics]).sum(0)
    central.replace_advantages(team / common_scale(float((team * team).sum()), cfg.samples))
    for c in critics:
        c.fit_critic()
    central.trpo_update()
    assert torch.equal(ref[-1].theta, central.theta)
    for r, h in zip(ref, hand, strict=True):  # the agents' critics fitted, the central one not
        for x, y in zip(r.critic.parameters(), h.critic.parameters(), strict=True):
            assert torch.equal(x, y)
    assert all(
        torch.equal(x, y)
        for x, y in zip(ref[-1].critic.parameters(), plain.critic.parameters(), strict=True)
    )
    inprocess.update_agents(cfg, [plain], 0)  # centralized TRPO on its own critic's advantages
    assert not torch.allclose(plain.theta, central.theta)  # the agents' critics changed the step
    with pytest.raises(ValueError):
        inprocess.agent_critic_learners(dataclasses.replace(cfg, mode="independent"))
    with pytest.raises(ValueError):
        inprocess.update_with_agent_critics(cfg, ref[1:], 0)


def test_agent_critics_method_runs_a_centralized_learner_and_keeps_its_policy(tmp_path):
    from matrpo.policies import load_final_policies

    args = parse_args([*ARGS[:1], "agent_critics", *ARGS[3:], "--out", str(tmp_path)])
    assert [(m, c.mode) for m, c in configs(args)] == [("agent_critics", "centralized")] * 2
    one_seed = [*ARGS[:1], "agent_critics", "--seeds", "0", *ARGS[6:]]
    assert main([*one_seed, "--out", str(tmp_path)]) == 0
    rows = list(csv.DictReader((tmp_path / "returns.csv").open()))
    assert {r["method"] for r in rows} == {"agent_critics", "random"} and len(rows) == 4
    # the policy that acts is kept: a centralized one (the agents' critic-only learners not)
    cfg, method, learners = load_final_policies(tmp_path / "policies" / "agent_critics_seed0.pt")
    assert method == "agent_critics" and [a.role for a in learners] == ["centralized"]
    from agent_node.agent import load_checkpoint

    last = load_checkpoint(tmp_path / "runs" / "agent_critics_seed0" / "central" / "checkpoint.pt")
    kept = learners[0].policy.state_dict()
    assert kept.keys() == last["policy"].keys()
    assert all(torch.equal(kept[k], last["policy"][k]) for k in kept)


def test_random_rows_equal_the_committed_paper_budget_rows():
    """The random policy's rows are what the committed sweeps hold (navigation N = 3, B = 100,
    T = 100, seed 0): a change of its action stream would show here."""
    import csv
    from pathlib import Path

    from matrpo.experiments import random_rows
    from run_contract.config import RunConfig

    root = Path(__file__).resolve().parents[2]
    with (root / "results/fig2/nav3/baselines/returns.csv").open() as f:
        committed = [r for r in csv.DictReader(f) if r["method"] == "random" and r["seed"] == "0"]
    cfg = RunConfig(iterations=3, episodes=100, steps=100, seed=0)
    got = random_rows(cfg)
    assert [r["team_return"] for r in got] == [float(r["team_return"]) for r in committed[:3]]


@pytest.mark.parametrize("mode", ["matrpo", "independent", "team_advantage"])
def test_time_metrics_mean_what_an_agent_process_measures(mode, monkeypatch):
    """In-process as in an agent process: `time/update_s` is the whole update, the critic
    fit and the policy step (`time/policy_step_s`) within it; the CSV's `update_s` is the
    policy step, averaged over learners."""
    from agent_node import inprocess
    from matrpo.experiments import iteration_row

    cfg = RunConfig(
        mode="independent" if mode == "team_advantage" else mode,
        iterations=1,
        episodes=2,
        steps=10,
    )
    cfg = dataclasses.replace(cfg, network=dataclasses.replace(cfg.network, hidden=(8,)))
    steps = {"critic": 0.02, "step": 0.03}
    real_fit, real_trpo = inprocess.Agent.fit_critic, inprocess.Agent.trpo_update
    real_admm = inprocess.run_admm

    def slow(seconds, real):  # each phase takes at least a known time
        def wrapped(*args, **kwargs):
            time.sleep(seconds)
            return real(*args, **kwargs)

        return wrapped

    monkeypatch.setattr(inprocess.Agent, "fit_critic", slow(steps["critic"], real_fit))
    monkeypatch.setattr(inprocess.Agent, "trpo_update", slow(steps["step"], real_trpo))
    monkeypatch.setattr(inprocess, "run_admm", slow(steps["step"] * cfg.agents, real_admm))
    update = (
        inprocess.update_with_team_advantage
        if mode == "team_advantage"
        else inprocess.update_agents
    )
    results = []
    inprocess.train_inprocess(cfg, results.append, update=update)
    (result,) = results
    for m in result.agent_metrics:
        assert m["time/critic_s"] >= steps["critic"]
        assert m["time/policy_step_s"] >= steps["step"]
        assert m["time/update_s"] >= m["time/critic_s"] + m["time/policy_step_s"]
        assert m["time/update_s"] < m["time/critic_s"] + m["time/policy_step_s"] + 1.0
    row = iteration_row(cfg, mode, result, 0.0)
    assert row["update_s"] == pytest.approx(
        np.mean([m["time/policy_step_s"] for m in result.agent_metrics])
    )


def test_each_method_names_the_mode_its_learners_run():
    from matrpo.sweep import TRAINED, Method
    from run_contract.roles import Mode

    assert {m: m.mode for m in Method} == {
        Method.MATRPO: Mode.MATRPO,
        Method.INDEPENDENT: Mode.INDEPENDENT,
        Method.CENTRALIZED: Mode.CENTRALIZED,
        Method.TEAM_ADVANTAGE: Mode.INDEPENDENT,
        Method.ONE_REGION: Mode.INDEPENDENT,
        Method.AGENT_CRITICS: Mode.CENTRALIZED,
        Method.RANDOM: None,
    }
    assert Method.RANDOM not in TRAINED and set(TRAINED) | {Method.RANDOM} == set(Method)
    with pytest.raises(SystemExit):  # every sweep adds the random policy; it is not asked for
        parse_args(["--methods", "random", "--out", "x"])


@pytest.mark.parametrize("flag", [False, True])
def test_the_baselines_step_with_the_line_search_their_config_names(flag, monkeypatch):
    """Agent.trpo_update hands trpo_step the line search its config names, on a real batch."""
    import dataclasses

    import agent_node.agent
    from agent_node import inprocess, trpo
    from agent_node.steps import make_learners
    from env_server import BatchedEnv
    from run_contract.config import RunConfig

    cfg = RunConfig(mode="centralized", iterations=1, episodes=4, steps=10)
    cfg = dataclasses.replace(cfg, update=dataclasses.replace(cfg.update, trpo_kl_estimate=flag))
    env = BatchedEnv(cfg.task, cfg.episodes, cfg.seed, **cfg.env_kwargs())
    agents = make_learners(cfg)
    inprocess.rollout(cfg, env, agents, 0)
    env.close()
    inprocess.scale_advantages(cfg, agents)
    seen = []

    def spy(*args, **kwargs):
        seen.append(kwargs["kl_estimate"])
        return trpo.trpo_step(*args, **kwargs)

    monkeypatch.setattr(agent_node.agent, "trpo_step", spy)
    agents[0].trpo_update()
    assert seen == [flag]
    assert agents[0].stats["trpo/kl"] <= cfg.update.max_kl
