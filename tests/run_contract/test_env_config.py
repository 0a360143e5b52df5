"""RunConfig for an env factory: its spaces travel in config.json; the paper's tasks derive
theirs from their parameters."""

from __future__ import annotations

import pytest

from run_contract.config import RunConfig, paper_update, with_overrides
from run_contract.sizes import obs_dims
from run_contract.spaces import ActionKind, ActionSpace, AgentSpace

SPACES = (
    AgentSpace("speaker_0", 3, ActionSpace.discrete(3)),
    AgentSpace("listener_0", 11, ActionSpace.discrete(5)),
)
ENV = "mpe2.simple_speaker_listener.simple_speaker_listener:parallel_env"


def test_an_env_config_round_trips_through_its_file(tmp_path):
    cfg = RunConfig(env=ENV, env_options={"max_cycles": 25}, env_spaces=SPACES)
    cfg.save(tmp_path / "config.json")
    back = RunConfig.load(tmp_path / "config.json")
    assert back == cfg and back.env_spaces == SPACES
    assert back.agents == 2 and back.agent_spaces() == SPACES
    assert back.env_kwargs() == {"max_cycles": 25} and back.env_name == ENV
    assert isinstance(back.env_spaces[0].action.kind, ActionKind)


def test_the_tasks_spaces_follow_from_their_parameters():
    for cfg in (RunConfig(n_agents=4), RunConfig(task="treasure", hunters=3, banks=2)):
        spaces = cfg.agent_spaces()
        assert [s.obs_dim for s in spaces] == obs_dims(cfg.task, cfg.n_agents, 3, 2)
        assert {s.action for s in spaces} == {ActionSpace.discrete(5)}
        assert len(spaces) == cfg.agents


def test_table_one_is_for_the_paper_tasks_only():
    """An env with 3 agents is not navigation N = 3: it keeps the update's defaults."""
    spaces = SPACES + (AgentSpace("x", 2, ActionSpace.discrete(2)),)
    env = RunConfig(env=ENV, env_spaces=spaces, update=RunConfig().update)
    assert paper_update(env) == env
    assert paper_update(RunConfig(task="treasure", hunters=6, banks=2)).update.beta == 5.0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"env": "no colon"}, "package.module:callable"),
        ({"env": "mod:"}, "package.module:callable"),
        ({"env_options": {"a": 1}}, "set env too"),
        ({"env_spaces": SPACES}, "set env too"),
        ({"env": ENV, "env_options": [1]}, "dict with string keys"),
    ],
)
def test_bad_env_fields_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RunConfig(**kwargs)


def test_an_env_without_spaces_names_what_fills_them():
    with pytest.raises(ValueError, match="inspect_env"):
        RunConfig(env=ENV).agent_spaces()


def test_env_options_are_set_as_json_and_spaces_are_not_settable():
    cfg = with_overrides(RunConfig(env=ENV), ['env_options={"max_cycles": 7}'])
    assert cfg.env_options == {"max_cycles": 7}
    with pytest.raises(ValueError, match="JSON object"):
        with_overrides(RunConfig(env=ENV), ["env_options=[1]"])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((ActionKind.DISCRETE, 1), ">= 2 actions"),
        ((ActionKind.BOX, 2, (0.0,), (1.0,)), "2 low/high bounds"),
        ((ActionKind.BOX, 1, (1.0,), (0.0,)), "above high"),
        ((ActionKind.DISCRETE, 3, (0.0,), (1.0,)), "no bounds"),
    ],
)
def test_bad_action_spaces_are_refused(args, message):
    with pytest.raises(ValueError, match=message):
        ActionSpace(*args)
