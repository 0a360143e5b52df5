"""A finished run's final policies are kept in its sweep (`matrpo.policies`), play as its
checkpoints do on any machine, and results/fig2/behaviour.py splits their return correctly."""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from agent_node.agent import load_checkpoint
from agent_node.policy import flat_params
from env_server import BatchedEnv
from matrpo import render, sweep
from matrpo.experiments import main
from matrpo.policies import export_final_policies, load_final_policies
from matrpo.sweep import SweepError, policy_file
from run_contract.config import RunConfig

ROOT = Path(__file__).resolve().parents[2]
TINY = ["--episodes", "2", "--steps", "10", "--admm-activations", "2", "--hidden", "8"]


def load_behaviour():
    path = ROOT / "results" / "fig2" / "behaviour.py"
    spec = importlib.util.spec_from_file_location("behaviour", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def finished_sweep(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sweep") / "s"
    args = ["--methods", "matrpo", "centralized", "--seeds", "0", "--iterations", "2", *TINY]
    assert main([*args, "--jobs", "1", "--out", str(out)]) == 0
    return out


def test_each_finished_run_keeps_its_final_policies_which_act_as_its_checkpoints(
    finished_sweep,
):
    out = finished_sweep
    kept = sorted(p.name for p in (out / "policies").iterdir())
    assert kept == ["centralized_seed0.pt", "matrpo_seed0.pt"]  # the random policy has none
    for entry in sweep.load_manifest(out)["runs"][1:]:
        want_cfg = sweep.run_config(entry)
        path = policy_file(out, entry["name"])
        cfg, method, agents = load_final_policies(path)
        assert (cfg, method) == (want_cfg, entry["method"])
        run_cfg, from_run = render.load_team(out / "runs" / entry["name"])
        assert render.load_team(path)[0] == cfg == run_cfg
        for name, agent, twin in zip(cfg.learner_names(), agents, from_run, strict=True):
            final = load_checkpoint(out / "runs" / entry["name"] / name / "checkpoint.pt")
            assert final["iteration"] == agent.iteration == cfg.iterations
            assert torch.equal(agent.theta, twin.theta)
            assert torch.equal(agent.theta, flat_params(twin.policy))
        env = BatchedEnv(cfg.task, 3, 5, backend=cfg.env_backend, **cfg.env_kwargs())
        obs = env.reset(seed=5)
        env.close()
        greedy = render.team_actions(cfg, agents, obs, True)
        assert np.array_equal(greedy, render.team_actions(cfg, from_run, obs, True))


def test_a_policy_file_differs_from_a_fresh_team(finished_sweep):
    """The comparison above can fail: a fresh team's parameters are not the trained ones."""
    path = policy_file(finished_sweep, "matrpo_seed0")
    cfg, _, trained = load_final_policies(path)
    from agent_node.steps import make_learners

    fresh = make_learners(cfg)
    assert all(not torch.equal(a.theta, b.theta) for a, b in zip(trained, fresh, strict=True))


def test_render_plays_a_policy_file_into_a_gif_here(finished_sweep, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # not beside the file: the policies folder is committed
    assert render.main([str(policy_file(finished_sweep, "matrpo_seed0")), "--steps", "3"]) == 0
    assert (tmp_path / "matrpo_seed0.gif").stat().st_size > 0
    assert not (finished_sweep / "policies" / "matrpo_seed0.gif").exists()


def test_each_agent_samples_from_its_own_stream(finished_sweep):
    """One seed for every agent's sampler would make agents with equal probabilities act
    alike; training derives one per agent, and so do render and behaviour.py."""
    _, _, agents = load_final_policies(policy_file(finished_sweep, "matrpo_seed0"))
    render.seed_actions(agents, 7)
    draws = [torch.rand(5, generator=a.act_gen) for a in agents]
    assert all(not torch.equal(draws[0], d) for d in draws[1:])
    render.seed_actions(agents, 7)
    assert all(
        torch.equal(torch.rand(5, generator=a.act_gen), d)
        for a, d in zip(agents, draws, strict=True)
    )


def test_a_new_sweep_in_an_old_folder_replaces_its_policy_files(finished_sweep, tmp_path):
    out = tmp_path / "s"
    shutil.copytree(finished_sweep, out)
    (out / "manifest.json").unlink()  # the old sweep is given up; its folder is reused
    args = ["--methods", "matrpo", "--seeds", "0", "--iterations", "1", *TINY]
    assert main([*args, "--jobs", "1", "--out", str(out)]) == 0
    cfg, _, agents = load_final_policies(policy_file(out, "matrpo_seed0"))
    assert cfg.iterations == agents[0].iteration == 1
    assert not policy_file(out, "centralized_seed0").exists()


def test_a_policy_file_that_cannot_be_written_leaves_the_sweep_whole(
    finished_sweep, tmp_path, monkeypatch, caplog
):
    import matrpo.policies

    def full_disk(run, path):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(matrpo.policies, "export_final_policies", full_disk)
    out = tmp_path / "s"
    args = ["--methods", "matrpo", "--seeds", "0", "1", "--iterations", "1", *TINY]
    assert main([*args, "--jobs", "1", "--out", str(out)]) == 0
    assert {e["status"] for e in sweep.load_manifest(out)["runs"]} == {"done"}
    assert "the final policies of matrpo_seed0 are not kept" in caplog.text
    assert "the final policies of matrpo_seed1 are not kept" in caplog.text
    assert not (out / "policies").exists()


def test_resume_keeps_the_policies_of_runs_finished_before_and_skips_absent_folders(
    finished_sweep, tmp_path
):
    out = tmp_path / "s"
    shutil.copytree(finished_sweep, out)
    shutil.rmtree(out / "policies")
    shutil.rmtree(out / "runs" / "centralized_seed0")  # as in a clone: folder not committed
    assert main(["--resume", str(out), "--jobs", "1"]) == 0
    assert sorted(p.name for p in (out / "policies").iterdir()) == ["matrpo_seed0.pt"]
    a = load_final_policies(policy_file(out, "matrpo_seed0"))[2]
    b = load_final_policies(policy_file(finished_sweep, "matrpo_seed0"))[2]
    assert all(torch.equal(x.theta, y.theta) for x, y in zip(a, b, strict=True))


def test_an_unfinished_run_or_a_foreign_file_is_refused(finished_sweep, tmp_path):
    entry = sweep.load_manifest(finished_sweep)["runs"][1]
    cfg = sweep.run_config(entry)
    longer = RunConfig.from_dict({**cfg.to_dict(), "iterations": cfg.iterations + 1})
    run = sweep.RunDir(finished_sweep / "runs" / entry["name"], longer, entry["method"])
    with pytest.raises(SweepError, match="not the run's last"):
        export_final_policies(run, tmp_path / "p.pt")
    assert not (tmp_path / "p.pt").exists()
    random_run = sweep.RunDir(finished_sweep / "runs" / "random_seed0", cfg, "random")
    with pytest.raises(SweepError, match="no parameters"):
        export_final_policies(random_run, tmp_path / "p.pt")

    good = torch.load(policy_file(finished_sweep, entry["name"]), weights_only=True)
    for broken, match in (
        ({k: v for k, v in good.items() if k != "config"}, "without a valid config"),
        ({**good, "policies": [[1, 2]] * len(good["policies"])}, "does not fit"),
        ({**good, "learners": good["learners"][:1]}, "its config has"),
    ):
        torch.save(broken, tmp_path / "broken.pt")
        with pytest.raises(ValueError, match=match):
            load_final_policies(tmp_path / "broken.pt")

    not_policies = tmp_path / "checkpoint.pt"
    shutil.copy(finished_sweep / "runs" / entry["name"] / "agent_0" / "checkpoint.pt", not_policies)
    with pytest.raises(ValueError, match="not a policy file of format"):
        load_final_policies(not_policies)

    class Planted:
        def __reduce__(self):
            return (Path.touch, (tmp_path / "ran",))

    planted = tmp_path / "planted.pt"
    torch.save({"format": 1, "x": Planted()}, planted)
    with pytest.raises(ValueError, match="not a data-only policy file"):
        load_final_policies(planted)
    assert not (tmp_path / "ran").exists()


def test_behaviour_measures_only_the_paper_s_rewards(tmp_path):
    behaviour = load_behaviour()
    for cfg in (
        RunConfig(task="navigation", reward_mode="shared"),
        RunConfig(task="treasure", hunters=2, banks=1, reward_mode="shared"),
        RunConfig(env="mpe2.simple_spread_v4:parallel_env"),
    ):
        with pytest.raises(ValueError, match="only the paper's two tasks with the paper's"):
            behaviour.check_measurable(cfg, tmp_path / "x.pt")
    behaviour.check_measurable(RunConfig(task="navigation"), tmp_path / "x.pt")
    behaviour.check_measurable(RunConfig(task="treasure", hunters=2, banks=1), tmp_path / "x.pt")


def test_behaviour_splits_the_team_return_into_coverage_and_collisions():
    """Against a reference computed here, step by step, from the positions of a second copy
    of the world (loops over agents and landmarks), on episodes as long as the task's: the
    last step is measured in its own world, not in the next episode's."""
    behaviour = load_behaviour()
    cfg = RunConfig(task="navigation", n_agents=4, steps=7, max_cycles=7)
    size = 0.15  # mpe2 simple_spread's agent radius
    rng = np.random.default_rng(0)
    actions = [rng.integers(0, 5, (behaviour.EPISODES, cfg.n_agents)) for _ in range(cfg.steps)]
    ref = BatchedEnv(cfg.task, behaviour.EPISODES, 0, max_cycles=cfg.steps + 5, n_agents=4)
    ref.reset(seed=behaviour.EVAL_SEED)
    coverage = collisions = team = 0.0
    for act in actions:
        team += float(ref.step(act).rewards.sum())  # the env's own rewards, every agent
        world = ref.snapshot()
        for pos, landmarks in zip(world["agent_pos"], world["landmark_pos"], strict=True):
            for lm in landmarks:
                coverage -= min(np.hypot(*(p - lm)) for p in pos)
            for i in range(cfg.n_agents):
                for j in range(cfg.n_agents):
                    if i != j and np.hypot(*(pos[i] - pos[j])) < 2 * size:
                        collisions -= 1
    behaviour.AWAY = 0.8  # about half of the square lies farther: some agents are leavers, some not
    end = np.hypot(world["agent_pos"][..., 0], world["agent_pos"][..., 1])  # (B, N)
    far = float((end > behaviour.AWAY).sum())
    leavers = [q for q in range(cfg.n_agents) if (end[:, q] > behaviour.AWAY).mean() > 0.5]
    ref.close()
    played = iter(actions)
    env = behaviour.open_episodes(cfg)
    terms = behaviour.navigation_terms(env, lambda obs, first: next(played), cfg.steps)
    env.close()
    n = behaviour.EPISODES
    assert terms["coverage"] == pytest.approx(coverage / n, rel=1e-9)
    # the rewards are float32: 1e-4 is far below one collision in 100 episodes (0.01)
    assert terms["collisions"] == pytest.approx(collisions / n, abs=1e-4)
    assert collisions < 0  # some agents touch: the collision term is tested too
    # the env's team return is what the two terms add up to (the rewards: float32)
    assert terms["team"] == pytest.approx(team / n, abs=1e-4)
    assert (coverage + collisions) / n == pytest.approx(team / n, abs=1e-4)
    assert 0 < terms["away"] == far / n
    assert terms["leavers"] == leavers and 0 < len(leavers) < cfg.n_agents


def greedy_hunters(env: BatchedEnv):
    """Hunters head for the nearest live treasure, or for the bank of the colour they hold;
    banks stay (moves along the larger axis of the way there: 1 -x, 2 +x, 3 -y, 4 +y)."""

    def act(obs, first):
        w = env.snapshot()
        held, pos = w["holding"], w["agent_pos"]
        hunters = held.shape[1]
        to_t = w["landmark_pos"][:, None] - pos[:, :hunters, None]  # (B, H, T, 2)
        dist = np.where(w["alive"][:, None], np.hypot(to_t[..., 0], to_t[..., 1]), np.inf)
        way = np.take_along_axis(to_t, dist.argmin(2)[..., None, None], axis=2)[:, :, 0]
        bank = np.take_along_axis(pos, (hunters + np.maximum(held, 0))[..., None], axis=1)
        way = np.where((held >= 0)[..., None], bank - pos[:, :hunters], way)
        along_x = np.abs(way[..., 0]) > np.abs(way[..., 1])
        moves = np.where(along_x, np.where(way[..., 0] > 0, 2, 1), np.where(way[..., 1] > 0, 4, 3))
        return np.concatenate([moves, np.zeros((len(pos), pos.shape[1] - hunters), int)], axis=1)

    return act


def test_behaviour_counts_treasure_pickups_and_deliveries_and_splits_by_role():
    """Against counts made here, hunter by hunter, from the holdings of a second copy of the
    world playing the same greedy hunters, and the rewards summed agent by agent (hunters
    first, then banks)."""
    behaviour = load_behaviour()
    cfg = RunConfig(task="treasure", hunters=3, banks=1, steps=40, max_cycles=40)
    n = behaviour.EPISODES
    ref = BatchedEnv(cfg.task, n, 0, hunters=3, banks=1, max_cycles=cfg.steps + 5)
    obs = ref.reset(seed=behaviour.EVAL_SEED)
    before = ref.snapshot()["holding"]
    pickups = deliveries = banks = collisions = team = 0.0
    act = greedy_hunters(ref)
    for _ in range(cfg.steps):
        res = ref.step(act(obs, None))
        after = ref.snapshot()["holding"]
        for b in range(n):
            for h in range(cfg.hunters):
                pickups += before[b, h] == -1 and after[b, h] != -1
                deliveries += before[b, h] != -1 and after[b, h] == -1
                collisions += res.rewards[b, h]
            banks += res.rewards[b, cfg.hunters]
            team += float(res.rewards[b].sum())
        before, obs = after, res.obs
    ref.close()
    env = behaviour.open_episodes(cfg)
    terms = behaviour.treasure_terms(env, greedy_hunters(env), cfg.steps)
    env.close()
    assert terms["pickups"] == pytest.approx(pickups / n) and pickups > 0
    assert terms["deliveries"] == pytest.approx(deliveries / n) and deliveries > 0
    assert terms["banks"] == pytest.approx(banks / n, rel=1e-6)
    assert terms["collisions"] == pytest.approx(collisions / n, abs=1e-6) and collisions < 0
    assert terms["team"] == pytest.approx(team / n, rel=1e-6)


def test_behaviour_tables_a_setting_from_its_sweeps_policy_files(tmp_path):
    behaviour = load_behaviour()
    setting = tmp_path / "treasure3"
    task = ["--task", "treasure", "--hunters", "2", "--banks", "1", "--iterations", "1", *TINY]
    for methods, seeds, sweep_dir in (
        (["independent"], ["0", "1"], "baselines"),
        (["matrpo"], ["0"], "matrpo_paper"),
    ):
        args = [*task, "--methods", *methods, "--seeds", *seeds, "--jobs", "1"]
        assert main([*args, "--out", str(setting / sweep_dir)]) == 0
    lines = behaviour.setting_section(setting)
    assert lines[0].startswith("| method | runs | team return | banks' term |")
    by_method = [line.split(" | ")[:2] for line in lines[2 : lines.index("")]]
    assert by_method == [
        ["| independent", "2"],
        ["| random", "1"],
        ["| matrpo [matrpo_paper]", "1"],
    ]
    per_run = [line.split(" | ")[:2] for line in lines[lines.index("Per run:") + 4 :]]
    assert per_run == [
        ["| independent", "0"],
        ["| independent", "1"],
        ["| random", "–"],
        ["| matrpo [matrpo_paper]", "0"],
    ]
