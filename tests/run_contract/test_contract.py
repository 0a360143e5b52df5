"""The run contract on its own: sizes equal the built worlds', modes stay plain strings on
disk, roles agree with what the processes do, atomic writes never leave half a file."""

from __future__ import annotations

import json
import os
import platform
import stat

import pytest

from env_server import BatchedEnv
from run_contract.config import RunConfig
from run_contract.plumbing import ExitCode, StopFlag, cpu_model, machine, signal_exit_code
from run_contract.roles import Mode
from run_contract.rundir import atomic_write, link_latest, open_private, private_dir
from run_contract.sizes import obs_dims


@pytest.mark.parametrize(
    "fields",
    [
        {"task": "navigation", "n_agents": 2},
        {"task": "navigation", "n_agents": 3},
        {"task": "navigation", "n_agents": 6},
        {"task": "treasure", "hunters": 2, "banks": 1},
        {"task": "treasure", "hunters": 6, "banks": 2},
        {"task": "treasure", "hunters": 9, "banks": 3},
    ],
)
def test_observation_sizes_are_those_of_the_built_world(fields):
    cfg = RunConfig(**fields)
    env = BatchedEnv(cfg.task, 1, 0, **cfg.env_kwargs())
    assert obs_dims(cfg.task, cfg.n_agents, cfg.hunters, cfg.banks) == env.obs_dims


def test_mode_is_a_type_in_memory_and_a_plain_string_on_disk(tmp_path):
    cfg = RunConfig(mode="independent")
    assert cfg.mode is Mode.INDEPENDENT
    cfg.save(tmp_path / "config.json")
    assert json.loads((tmp_path / "config.json").read_text())["mode"] == "independent"
    assert RunConfig.load(tmp_path / "config.json") == cfg
    with pytest.raises(ValueError, match="mode must be one of"):
        RunConfig(mode="central")
    with pytest.raises(ValueError, match="topology must be one of"):
        RunConfig(topology="torus")


def test_task_is_a_type_in_memory_and_a_plain_string_on_disk(tmp_path):
    from run_contract.tasks import Task

    cfg = RunConfig(task="treasure", hunters=2, banks=1)
    assert cfg.task is Task.TREASURE and cfg.agents == 3
    cfg.save(tmp_path / "config.json")
    assert json.loads((tmp_path / "config.json").read_text())["task"] == "treasure"
    assert RunConfig.load(tmp_path / "config.json") == cfg
    assert RunConfig.load(tmp_path / "config.json").task is Task.TREASURE
    with pytest.raises(ValueError, match=r"task must be one of \['navigation', 'treasure'\]"):
        RunConfig(task="spread")


@pytest.mark.parametrize(
    ("mode", "names", "views_of_0", "heads", "columns_of_1", "act_heads_of_1", "admm"),
    [
        (Mode.MATRPO, ["agent_0", "agent_1", "agent_2"], [0], 3, [0, 1, 2], [1], True),
        (Mode.INDEPENDENT, ["agent_0", "agent_1", "agent_2"], [0], 1, [1], [0], False),
        (Mode.CENTRALIZED, ["central"], [0, 1, 2], 3, [0, 1, 2], [0, 1, 2], False),
    ],
)
def test_each_role_knows_its_learners(
    mode, names, views_of_0, heads, columns_of_1, act_heads_of_1, admm
):
    n = 3
    assert mode.learner_names(n) == names
    assert mode.views(0, n) == views_of_0
    assert mode.n_heads(n) == heads
    assert mode.action_columns(1, n) == columns_of_1
    assert mode.act_heads(1, n) == act_heads_of_1
    assert mode.runs_admm is admm
    assert RunConfig(mode=mode).learner_names() == names


def test_an_atomic_write_that_fails_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "state.bin"
    atomic_write(path, b"old")

    def half_then_fail(f):
        f.write(b"half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, half_then_fail)
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.bin"]
    atomic_write(path, lambda f: f.write(b"new"))
    assert path.read_bytes() == b"new"


def mode_of(path) -> int:
    return stat.S_IMODE(os.lstat(path).st_mode)


def test_private_files_are_0600_in_0700_folders_and_config_json_stays_readable(tmp_path):
    """atomic_write and open_private create 0600 files (a new parent 0700), also over an
    existing wider file; private_dir makes a folder an earlier run left open private, all of
    it, without following a link out of it; a public file keeps the umask's mode."""
    atomic_write(tmp_path / "agent_0" / "checkpoints" / "iteration_000001.pt", b"state")
    assert mode_of(tmp_path / "agent_0" / "checkpoints") == 0o700
    assert mode_of(tmp_path / "agent_0" / "checkpoints" / "iteration_000001.pt") == 0o600
    wide = tmp_path / "env_server" / "returns.jsonl"
    wide.parent.mkdir(mode=0o755)
    wide.write_text("{}\n")
    os.chmod(wide, 0o644)
    outside = tmp_path / "outside.txt"
    outside.write_text("not ours")
    os.chmod(outside, 0o644)
    (wide.parent / "link").symlink_to(outside)
    assert private_dir(wide.parent) == wide.parent
    assert mode_of(wide.parent) == 0o700 and mode_of(wide) == 0o600
    assert mode_of(outside) == 0o644  # a link is not followed
    os.chmod(wide, 0o644)
    with open_private(wide, "a", encoding="utf-8") as f:
        f.write("{}\n")
    assert mode_of(wide) == 0o600 and wide.read_text() == "{}\n{}\n"
    with open_private(tmp_path / "agent_0" / "metrics.jsonl", "ab") as f:
        f.write(b"x")
    assert mode_of(tmp_path / "agent_0" / "metrics.jsonl") == 0o600
    with pytest.raises(ValueError, match="write mode"):
        open_private(wide, "r")
    with pytest.raises(OSError):  # a link planted in the folder is not followed
        open_private(wide.parent / "link", "a")
    assert outside.read_text() == "not ours" and mode_of(outside) == 0o644
    link_latest(tmp_path / "agent_0" / "checkpoints" / "iteration_000001.pt",
                tmp_path / "agent_0" / "checkpoint.pt")  # fmt: skip
    assert mode_of(tmp_path / "agent_0" / "checkpoint.pt") == 0o600
    umask = os.umask(0o022)
    try:
        RunConfig().save(tmp_path / "config.json")
    finally:
        os.umask(umask)
    assert mode_of(tmp_path / "config.json") == 0o644


def test_exit_codes_and_the_stop_flag():
    assert [int(c) for c in ExitCode] == [0, 1, 2, 3]
    assert signal_exit_code(15) == 143
    stop = StopFlag()
    assert not stop.is_set()
    stop(15, None)  # as the signal handler is called
    assert stop.is_set() and stop.signum == 15


def test_loading_a_config_written_before_a_field_existed_names_it(tmp_path, caplog, monkeypatch):
    from run_contract import config as config_module

    monkeypatch.setattr(config_module, "_WARNED", set())  # warned once per process
    import json
    import logging

    from run_contract.config import RunConfig

    path = tmp_path / "config.json"
    RunConfig(iterations=7).save(path)
    with caplog.at_level(logging.WARNING, logger="run_contract.config"):
        assert RunConfig.load(path).iterations == 7
    assert caplog.records == []  # a complete file: nothing to say
    data = json.loads(path.read_text())
    del data["update"]["primal_cg_iters"], data["update"]["beta"], data["tensorboard"]
    del data["env"], data["env_spaces"]
    path.write_text(json.dumps(data))
    with caplog.at_level(logging.WARNING, logger="run_contract.config"):
        cfg = RunConfig.load(path)
    assert cfg.update.primal_cg_iters == data["update"]["cg_iters"]  # what it meant then
    (record,) = caplog.records
    assert "update.primal_cg_iters" in record.getMessage()
    assert "update.beta" in record.getMessage()
    assert str(path) in record.getMessage()
    # fields whose default is what every older config did are not worth a warning
    for neutral in ("tensorboard", "env", "env_spaces"):
        assert neutral not in record.getMessage()


def test_a_config_from_before_primal_cg_iters_keeps_its_cg_budget():
    import json
    from pathlib import Path

    from run_contract.config import RunConfig

    root = Path(__file__).resolve().parents[2]
    manifest = root / "results/admm_variants/gn_copies_jacobi_b1_stop_cg4/manifest.json"
    entry = json.loads(manifest.read_text())["runs"][-1]
    assert "primal_cg_iters" not in entry["config"]["update"]  # written before the field
    assert RunConfig.from_dict(entry["config"]).update.primal_cg_iters == 4
    fresh = RunConfig().to_dict()
    fresh["update"]["primal_cg_iters"] = 3
    assert RunConfig.from_dict(fresh).update.primal_cg_iters == 3  # a saved value wins


def test_the_machine_names_the_cpu_model(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: X\nmodel name\t: Test CPU 9000\n\nprocessor\t: 1")
    assert cpu_model(info) == "Test CPU 9000"
    assert cpu_model(tmp_path / "absent") == (
        platform.processor() or platform.machine() or "unknown CPU"
    )
    here = machine("torch x")
    assert here.startswith(cpu_model()) and here.endswith(", torch x")
    assert f"{os.cpu_count()} cores" in here
