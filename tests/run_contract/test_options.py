"""The config's options with several kinds are types in memory and plain strings on disk."""

from __future__ import annotations

import dataclasses
import json

import pytest

from run_contract.config import RunConfig
from run_contract.hyperparameters import PAPER_STEP, CriticConfig, NetworkConfig, UpdateConfig
from run_contract.options import (
    AdvScale,
    EnvBackend,
    HistoryKind,
    LinkValues,
    OtherHeads,
    PrimalStep,
    RewardMode,
    ScheduleKind,
    option,
)

# every option field of every config class, with its kind and a non-default value
FIELDS = [
    (RunConfig, "schedule", ScheduleKind, "cyclic"),
    (RunConfig, "reward_mode", RewardMode, "shared"),
    (RunConfig, "env_backend", EnvBackend, "mpe2"),
    (UpdateConfig, "primal", PrimalStep, "fisher"),
    (UpdateConfig, "other_heads", OtherHeads, "network"),
    (UpdateConfig, "link_values", LinkValues, "exact"),
    (CriticConfig, "adv_scale", AdvScale, "own"),
    (CriticConfig, "history", HistoryKind, "diff"),
    (NetworkConfig, "policy_history", HistoryKind, "stack"),
]


def test_every_option_field_is_declared_with_its_kind():
    for cls, name, kind, _ in FIELDS:
        field = {f.name: f for f in dataclasses.fields(cls)}[name]
        assert field.type == kind.__name__, (cls.__name__, name)
        assert isinstance(field.default, kind), (cls.__name__, name)


@pytest.mark.parametrize(("cls", "name", "kind", "value"), FIELDS)
def test_a_string_becomes_its_member_and_a_typo_is_refused(cls, name, kind, value):
    made = cls(**{name: value})
    assert getattr(made, name) is kind(value)
    with pytest.raises(ValueError, match=name):
        cls(**{name: value + "x"})


def test_options_are_plain_strings_in_config_json_and_members_when_loaded(tmp_path):
    cfg = RunConfig(
        schedule="matching",
        reward_mode="shared",
        update=dataclasses.replace(UpdateConfig(), **PAPER_STEP),
        critic=CriticConfig(adv_scale="none", history="stack"),
        network=NetworkConfig(policy_history="diff"),
    )
    cfg.save(tmp_path / "config.json")
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["schedule"] == "matching" and type(saved["schedule"]) is str
    assert saved["update"]["primal"] == "fisher" and saved["update"]["other_heads"] == "network"
    assert saved["critic"]["adv_scale"] == "none" and saved["network"]["policy_history"] == "diff"
    loaded = RunConfig.load(tmp_path / "config.json")
    assert loaded == cfg
    assert loaded.schedule is ScheduleKind.MATCHING
    assert loaded.update.primal is PrimalStep.FISHER
    assert loaded.update.link_values is LinkValues.EXACT
    assert loaded.critic.history is HistoryKind.STACK
    assert loaded.network.policy_history is HistoryKind.DIFF


def test_option_names_the_field_and_the_allowed_values():
    assert option(PrimalStep, "exact", "primal") is PrimalStep.EXACT
    assert option(PrimalStep, PrimalStep.FISHER, "primal") is PrimalStep.FISHER
    with pytest.raises(ValueError) as caught:
        option(AdvScale, "team", "critic.adv_scale")
    assert str(caught.value) == (
        "critic.adv_scale must be one of 'pooled', 'none', 'own', got 'team'"
    )


def test_only_the_fisher_steps_use_fisher_products():
    assert [p for p in PrimalStep if p.uses_fisher] == [PrimalStep.FISHER, PrimalStep.EXACT]


def test_the_update_config_lists_every_bad_option_together_with_its_allowed_values():
    with pytest.raises(ValueError) as caught:
        UpdateConfig(primal="newton", link_values="cubic", beta=-1)
    text = str(caught.value)
    assert "primal must be one of 'fisher', 'gauss_newton', 'exact', got 'newton'" in text
    assert "link_values must be one of 'linear', 'exact', got 'cubic'" in text
    assert "; beta (" in text
