"""`with_overrides`: SECTION.FIELD=VALUE assignments parsed by each field's declared type."""

from __future__ import annotations

import dataclasses

import pytest

from run_contract.config import (
    OverrideError,
    RunConfig,
    parse_value,
    settable_fields,
    with_overrides,
)
from run_contract.roles import Mode


def test_values_are_parsed_by_the_field_type_and_land_in_their_section():
    cfg = with_overrides(
        RunConfig(),
        [
            "update.beta=3",  # float from an int literal
            "critic.epochs=10",
            "update.guard_merit=false",
            "update.warm_start=On",
            "update.link_values=exact",
            "schedule=random",
            "network.hidden=64,32",
            "mode=independent",
            "edges=[[0,1],[1,2]]",
            "topology=edges",
            "step_timeout_s=1e3",
        ],
    )
    assert cfg.update.beta == 3.0 and isinstance(cfg.update.beta, float)
    assert cfg.critic.epochs == 10 and isinstance(cfg.critic.epochs, int)
    assert cfg.update.guard_merit is False and cfg.update.warm_start is True
    assert cfg.update.link_values == "exact" and cfg.schedule == "random"
    assert cfg.network.hidden == (64, 32)
    assert cfg.mode is Mode.INDEPENDENT
    assert cfg.edges == ((0, 1), (1, 2)) and cfg.topology == "edges"
    assert cfg.step_timeout_s == 1000.0
    # everything not named keeps its value; the result round-trips through config.json
    untouched = dataclasses.replace(
        cfg,
        update=dataclasses.replace(
            cfg.update, beta=1.0, guard_merit=True, warm_start=True, link_values="linear"
        ),
    )
    assert untouched.update == RunConfig().update
    assert RunConfig.from_dict(cfg.to_dict()) == cfg
    assert with_overrides(cfg, []) is cfg


@pytest.mark.parametrize(
    ("text", "hidden"),
    [("8", (8,)), ("8,", (8,)), ("(8, 4)", (8, 4)), ("[8, 4]", (8, 4)), ("()", ()), ("", ())],
)
def test_tuples_take_commas_parentheses_or_json(text, hidden):
    assert with_overrides(RunConfig(), [f"network.hidden={text}"]).network.hidden == hidden


@pytest.mark.parametrize(
    ("assignment", "message"),
    [
        ("update.betta=3", "unknown field 'update.betta' (did you mean update.beta"),
        ("beta=3", "unknown field 'beta'"),
        ("nothing.beta=3", "unknown field 'nothing'"),
        ("update=3", "update is a section; set one of its fields: update.max_kl"),
        ("schedule.kind=x", "schedule is a field (one of cyclic, random, matching, jacobi), not"),
        ("update.beta", "expected SECTION.FIELD=VALUE"),
        ("=3", "expected SECTION.FIELD=VALUE"),
        ("update.beta=fast", "update.beta expects float: 'fast' is not a number"),
        ("critic.epochs=2.5", "critic.epochs expects int: '2.5' is not an integer"),
        ("update.guard=maybe", "update.guard expects bool"),
        ("mode=central", "mode expects one of matrpo, independent, centralized"),
        ("schedule=sometimes", "schedule expects one of cyclic, random, matching, jacobi"),
        ("update.primal=newton", "update.primal expects one of fisher, gauss_newton, exact"),
        ("critic.adv_scale=team", "critic.adv_scale expects one of pooled, none, own"),
        ("network.hidden=8,x", "'x' is not an integer"),
        ("network.hidden=8,,4", "has an empty item"),
        ("network.hidden=[8", "is not a JSON list"),
        ("edges=[[0,1,2]]", "has 3 items, expected 2"),
        # parsed, but refused by the configs' own checks
        ("update.beta=-1", "invalid UpdateConfig fields: beta"),
        ("critic.gamma=2", "need 0 < gamma <= 1"),
    ],
)
def test_bad_assignments_are_refused_naming_the_assignment(assignment, message):
    with pytest.raises(OverrideError) as caught:
        with_overrides(RunConfig(), [assignment])
    assert message in str(caught.value)
    assert str(caught.value).startswith(repr(assignment))
    assert isinstance(caught.value, ValueError)


def test_the_same_field_twice_is_an_error_not_a_silent_winner():
    with pytest.raises(OverrideError, match="update.beta is already set by 'update.beta=2'"):
        with_overrides(RunConfig(), ["update.beta=2", "update.beta=3"])


def test_every_settable_field_is_a_leaf_that_accepts_its_own_value():
    fields = settable_fields()
    assert {"update.beta", "critic.epochs", "network.hidden", "schedule", "edges"} <= set(fields)
    assert not any(name in fields for name in ("update", "critic", "network"))
    cfg = RunConfig()
    for name, hint in fields.items():
        obj = cfg
        for part in name.split("."):
            obj = getattr(obj, part)
        if isinstance(obj, tuple):
            text = ",".join(map(str, obj)) if all(isinstance(x, int) for x in obj) else "[]"
        else:
            text = str(obj.value if hasattr(obj, "value") else obj)
        assert parse_value(text, hint) == obj, name
        assert with_overrides(cfg, [f"{name}={text}"]) == cfg, name


def test_an_assignment_refused_until_another_lands_is_applied_after_it():
    """update.guard=true needs update.other_heads=network (the default is copies, which the
    guard refuses), in whichever order they come."""
    for order in (
        ["update.guard=true", "update.other_heads=network"],
        ["update.other_heads=network", "update.guard=true"],
    ):
        cfg = with_overrides(RunConfig(), order)
        assert cfg.update.other_heads == "network" and cfg.update.guard is True
    with pytest.raises(OverrideError, match="guard"):
        with_overrides(RunConfig(), ["update.guard=true", "update.beta=2"])
