"""Authentication and access control (issue 7): the generated policy (pure) and a real router
process enforcing it on 127.0.0.1."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import time
from importlib.metadata import version

import pytest
import zenoh
from bus_procs import kill, start_router
from packaging.version import Version

from bus import (
    Bus,
    CtlMsg,
    action_key,
    alive_key,
    all_action_keys,
    all_alive_keys,
    all_error_keys,
    error_key,
    kx_key,
    obs_key,
    scale_key,
)
from bus.access import (
    CREDENTIALS_ENV,
    PASSWORDS_FILE,
    access_control,
    access_sections,
    agent_user,
    credentials_from_env,
    includes,
    load_credentials,
    new_credentials,
    users,
    write_credentials,
)
from tests.procs import deliver, free_port, wait_until
from topology import from_edges, ring

RUN = "acl"


def _rules(acl: dict, user: str) -> dict[str, set[str]]:
    """Rule name (after ``user/``) -> key expressions, for the rules of ``user``'s policy."""
    (policy,) = [p for p in acl["policies"] if p["subjects"] == [user]]
    by_id = {r["id"]: r for r in acl["rules"]}
    return {rid.split("/", 1)[1]: set(by_id[rid]["key_exprs"]) for rid in policy["rules"]}


def _no_nulls(value):
    if isinstance(value, dict):
        return {k: _no_nulls(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_no_nulls(v) for v in value]
    return value


# ---------------------------------------------------------------------- the policy (pure)


def test_ring_of_4_agent_gets_exactly_its_links_keys():
    # the ring built by hand, not by topology.ring: 0-1, 1-2, 2-3, 0-3
    graph = from_edges(4, [(0, 1), (1, 2), (2, 3), (0, 3)])
    acl = access_control(RUN, graph, "matrpo")
    p = f"matrpo/{RUN}"
    for q in range(4):
        nbrs = {(q + 1) % 4, (q + 3) % 4}
        edges = {(min(q, o), max(q, o)): o for o in nbrs}
        sends = {f"{p}/link/{i}-{j}/{q}" for i, j in edges}
        hears = {f"{p}/link/{i}-{j}/{o}" for (i, j), o in edges.items()}
        rules = _rules(acl, f"agent_{q}")
        links = {name: {k for k in keys if "/link/" in k} for name, keys in rules.items()}
        assert links["put"] == sends, q
        assert links["subscribe"] == hears, q
        assert links["receive"] == hears, q
        others = set(range(4)) - {q}
        own_error = f"{p}/ctl/error/agent_{q}"  # its own error key only
        # the secure sum: its own public key and share; every other agent's
        expected_put = {f"{p}/agent/{q}/action", own_error, f"{p}/kx/{q}", f"{p}/scale/{q}",
                        *sends}  # fmt: skip
        expected_sub = {f"{p}/env/obs/{q}", f"{p}/ctl/error/*", *hears}
        expected_sub |= {f"{p}/{kind}/{o}" for kind in ("kx", "scale") for o in others}
        assert rules["put"] == expected_put, q
        assert rules["subscribe"] == expected_sub, q
        assert rules["receive"] >= {f"{p}/{kind}/{o}" for kind in ("kx", "scale") for o in others}
        assert not {f"{p}/kx/{q}", f"{p}/scale/{q}"} & rules["receive"], q
        assert rules["token"] == {f"{p}/alive/agent/{q}"}
        watched = {f"{p}/alive/env/0", *(f"{p}/alive/agent/{o}" for o in nbrs | others)}
        assert rules["watch"] == watched, q
        # no other agent's observation, anywhere in agent q's grants
        every = set().union(*rules.values())
        assert {k for k in every if "/env/obs/" in k} == {f"{p}/env/obs/{q}"}


def test_env_server_and_baselines():
    p = f"matrpo/{RUN}"
    acl = access_control(RUN, ring(3), "matrpo")
    env = _rules(acl, "env_server")
    assert env["put"] == {f"{p}/env/obs/{q}" for q in range(3)} | {
        f"{p}/ctl/done",
        f"{p}/ctl/error/env",
    }
    assert env["subscribe"] == {f"{p}/agent/*/action", f"{p}/ctl/error/*"}
    errors = {f"{p}/ctl/error/{s}" for s in ("env", "agent_0", "agent_1", "agent_2")}
    assert env["receive"] == {f"{p}/agent/{q}/action" for q in range(3)} | errors
    assert env["see-tokens"] == {f"{p}/alive/agent/{q}" for q in range(3)}
    # a publisher must learn of the wildcard subscription of the env server
    assert f"{p}/agent/*/action" in _rules(acl, "agent_1")["learn-subscribers"]
    indep = _rules(access_control(RUN, ring(3), "independent"), "agent_1")
    assert not any(
        part in k for part in ("/link/", "/scale/", "/kx/") for k in set().union(*indep.values())
    )
    central = access_control(RUN, ring(3), "centralized")
    assert [s["id"] for s in central["subjects"]] == ["env_server", "central"]
    rules = _rules(central, "central")
    assert rules["put"] == {f"{p}/agent/{q}/action" for q in range(3)} | {f"{p}/ctl/error/central"}
    assert _rules(central, "env_server")["watch"] == {f"{p}/alive/central/*"}


def test_policy_shape_is_default_deny_and_valid_for_zenoh(tmp_path):
    for mode in ("matrpo", "independent", "centralized"):
        sections = access_sections(RUN, ring(5), mode, tmp_path / PASSWORDS_FILE)
        acl = sections["access_control"]
        assert acl["enabled"] is True and acl["default_permission"] == "deny"
        assert all(r["permission"] == "allow" and len(r["flows"]) == 1 for r in acl["rules"])
        ids = [r["id"] for r in acl["rules"]]
        assert len(ids) == len(set(ids))
        assert [s["usernames"] for s in acl["subjects"]] == [[u] for u in users(5, mode)]
        # zenoh's own config schema accepts it (the same parser as zenohd's)
        zenoh.Config.from_json5(json.dumps({"mode": "router", **sections}))


def test_includes():
    assert includes("a/*/c", "a/b/c") and not includes("a/*/c", "a/b/d")
    assert includes("a/**", "a/b/c") and includes("a/**", "a")
    assert not includes("a/b", "a/*") and not includes("a/*", "a/b/c")


def test_credentials_files_are_private_and_consistent(tmp_path, monkeypatch):
    creds = new_credentials(users(3, "matrpo"))
    assert len(set(creds.values())) == 4 and all(len(p) >= 32 for p in creds.values())
    directory = tmp_path / "creds"
    passwords = write_credentials(directory, creds)
    assert stat.S_IMODE(directory.stat().st_mode) == 0o700
    for path in directory.iterdir():
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    lines = dict(line.split(":", 1) for line in passwords.read_text().splitlines())
    assert lines == creds
    for user, password in creds.items():
        assert load_credentials(directory / f"{user}.json") == {"user": user, "password": password}
    monkeypatch.setenv(CREDENTIALS_ENV, str(directory / "agent_2.json"))
    assert credentials_from_env()["user"] == "agent_2"
    monkeypatch.delenv(CREDENTIALS_ENV)
    assert credentials_from_env() == {}
    with pytest.raises(ValueError):
        new_credentials(["bad:name"])


def test_matrpo_access_writes_a_zenohd_config(tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "matrpo.access", "--out", str(out), "--agents", "4"]
    cmd += ["--run-id", "compose", "--dictionary-path", "/etc/zenoh/passwords.txt"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    text = (out / "zenohd.json5").read_text()
    assert text.startswith("//")  # a JSON5 comment: zenoh's parser must take it
    cfg = zenoh.Config.from_file(str(out / "zenohd.json5"))
    assert json.loads(cfg.get_json("mode")) == "router"
    usrpwd = json.loads(cfg.get_json("transport/auth/usrpwd"))
    assert usrpwd["dictionary_file"] == "/etc/zenoh/passwords.txt"
    acl = json.loads(cfg.get_json("access_control"))
    assert acl["default_permission"] == "deny"
    # zenoh fills every unset field with null; before 1.3 it has no policy `id` and drops it
    expected = access_control("compose", ring(4), "matrpo")
    if Version(version("eclipse-zenoh")) < Version("1.3"):
        expected["policies"] = [
            {k: v for k, v in p.items() if k != "id"} for p in expected["policies"]
        ]
    assert _no_nulls(acl) == expected
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted([*(f"{u}.json" for u in users(4, "matrpo")), PASSWORDS_FILE,
                            "zenohd.json5"])  # fmt: skip
    for user in users(4, "matrpo"):
        assert stat.S_IMODE((out / f"{user}.json").stat().st_mode) == 0o600
    # no password is ever printed
    for line in (out / PASSWORDS_FILE).read_text().splitlines():
        assert line.split(":", 1)[1] not in done.stdout + done.stderr
    # a mode or topology it does not know is refused before anything is written
    for flag, value in (("--mode", "central"), ("--topology", "torus")):
        bad = subprocess.run([*cmd[:3], "--out", str(tmp_path / "bad"), "--run-id", "x", flag,
                              value], capture_output=True, text=True, timeout=60)  # fmt: skip
        assert bad.returncode == 2 and f"argument {flag}: invalid choice: '{value}'" in bad.stderr
    assert not (tmp_path / "bad").exists()


def test_matrpo_access_per_process_dirs_give_each_reader_only_its_files(tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "matrpo.access", "--out", str(out), "--agents", "2"]
    cmd += ["--run-id", "compose", "--per-process-dirs"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    tree = {p.relative_to(out).as_posix() for p in out.rglob("*")}
    expected = {"router", "router/zenohd.json5", f"router/{PASSWORDS_FILE}"}
    for user in users(2, "matrpo"):
        expected |= {user, f"{user}/{user}.json"}
    assert tree == expected
    for user in users(2, "matrpo"):
        assert stat.S_IMODE((out / user).stat().st_mode) == 0o700
        assert stat.S_IMODE((out / user / f"{user}.json").stat().st_mode) == 0o600
    assert stat.S_IMODE((out / "router" / PASSWORDS_FILE).stat().st_mode) == 0o600
    # the dictionary and each process's file hold the same password; the config names the
    # dictionary next to it (no --dictionary-path)
    lines = dict(x.split(":", 1) for x in (out / "router" / PASSWORDS_FILE).read_text().split())
    for user in users(2, "matrpo"):
        assert load_credentials(out / user / f"{user}.json") == {
            "user": user,
            "password": lines[user],
        }
    cfg = zenoh.Config.from_file(str(out / "router" / "zenohd.json5"))
    usrpwd = json.loads(cfg.get_json("transport/auth/usrpwd"))
    assert usrpwd["dictionary_file"] == str((out / "router" / PASSWORDS_FILE).resolve())


# ---------------------------------------------------------------------- a real router


@pytest.fixture(scope="module")
def acl_router(tmp_path_factory):
    """A router process enforcing the ring-of-4 policy; credentials for every agent, the env
    server, and 'intruder': a valid user the policy does not mention."""
    directory = tmp_path_factory.mktemp("acl")
    creds = new_credentials([*users(4, "matrpo"), "intruder"])
    passwords = write_credentials(directory, creds)
    access = directory / "access.json5"
    access.write_text(json.dumps(access_sections(RUN, ring(4), "matrpo", passwords)))
    port = free_port()
    proc = start_router(port, "--access", str(access))
    try:
        yield f"tcp/127.0.0.1:{port}", creds
        assert proc.poll() is None, "router died during the tests"
    finally:
        kill(proc)


def _client(endpoint: str, creds: dict[str, str], user: str) -> Bus:
    return Bus.client(endpoint, name=user, user=user, password=creds[user]).open()


def test_valid_user_without_policy_and_other_agents_receive_no_observation(acl_router):
    endpoint, creds = acl_router
    key0, key1 = obs_key(RUN, 0), obs_key(RUN, 1)
    every = f"matrpo/{RUN}/**"
    with (
        _client(endpoint, creds, "env_server") as env,
        _client(endpoint, creds, "agent_0") as a0,
        _client(endpoint, creds, "agent_1") as a1,
        _client(endpoint, creds, "intruder") as intruder,
    ):
        intruder.subscribe(key0)
        intruder.subscribe(every)
        a1.subscribe(key0)  # another agent's observation key
        a1.subscribe(key1)  # its own: the positive control for agent_1
        a0.subscribe(key0)
        deliver(env, key0, a0, key0)
        deliver(env, key1, a1, key1)
        assert a0.pending(key0) == 5
        assert a1.pending(key1) == 5
        assert a1.pending(key0) == 0
        assert intruder.pending(key0) == 0
        assert intruder.pending(every) == 0


def test_agent_cannot_forge_another_agents_action_or_token(acl_router):
    endpoint, creds = acl_router
    actions = all_action_keys(RUN)
    with (
        _client(endpoint, creds, "agent_0") as a0,
        _client(endpoint, creds, "agent_1") as a1,
        _client(endpoint, creds, "intruder") as intruder,
        _client(endpoint, creds, "env_server") as env,
    ):
        # publishers declared before the env server's wildcard subscription: they must learn
        # of it (the 'learn-subscribers' grant), else nothing would arrive at all
        a0.publisher(action_key(RUN, 0))
        a1.publisher(action_key(RUN, 0))
        intruder.publisher(action_key(RUN, 0))
        time.sleep(0.3)
        env.subscribe(actions)
        seen: list[tuple[str, bool]] = []
        env.watch_tokens(all_alive_keys(RUN, "agent"), lambda k, alive: seen.append((k, alive)))
        deliver(a0, action_key(RUN, 0), env, actions)  # the path works end to end
        while env.recv(actions, timeout=0) is not None:
            pass
        a1.declare_token(alive_key(RUN, "agent", 3))  # agent_1 posing as agent_3
        intruder.declare_token(alive_key(RUN, "agent", 2))
        for _ in range(5):
            a1.put(action_key(RUN, 0), b"forged")
            intruder.put(action_key(RUN, 0), b"forged")
        a0.declare_token(alive_key(RUN, "agent", 0))
        for i in range(5):
            a0.put(action_key(RUN, 0), b"late%d" % i)
        assert wait_until(lambda: env.pending(actions) >= 5, 5)
        assert wait_until(lambda: (alive_key(RUN, "agent", 0), True) in seen, 5)
        time.sleep(0.3)  # time for the forged ones to arrive, if they could
        payloads = []
        while (got := env.recv(actions, timeout=0)) is not None:
            payloads.append(got[1])
        assert payloads == [b"late%d" % i for i in range(5)]
        assert seen == [(alive_key(RUN, "agent", 0), True)]


def test_agent_can_report_an_error_only_in_its_own_name(acl_router):
    """agent_1's credentials: its own error key reaches the env server and agent_0 (positive
    control); agent_2's and the env server's error keys never do, so it cannot stop the run
    in anyone else's name."""
    endpoint, creds = acl_router
    errors = all_error_keys(RUN)
    with (
        _client(endpoint, creds, "agent_1") as a1,
        _client(endpoint, creds, "agent_0") as a0,
        _client(endpoint, creds, "env_server") as env,
    ):
        for rx in (env, a0):
            rx.subscribe(errors)
        for other in ("agent_2", "env"):  # declared before the subscriptions' probes finish
            a1.publisher(error_key(RUN, other))
        deliver(a1, error_key(RUN, "agent_1"), env, errors)
        got = 0
        while a0.recv(errors, timeout=0.5) is not None:  # a0 got the positive control too
            got += 1
        assert got >= 5, got  # at least deliver's n messages after its probes
        while env.recv(errors, timeout=0) is not None:
            pass
        for _ in range(5):
            a1.put(error_key(RUN, "agent_2"), CtlMsg.error("disk full", "agent_2").encode())
            a1.put(error_key(RUN, "env"), CtlMsg.error("disk full", "env").encode())
        time.sleep(0.5)  # time for the forged ones to arrive, if they could
        assert env.pending(errors) == 0
        assert a0.pending(errors) == 0


def test_agent_can_put_only_its_own_public_key_and_share(acl_router):
    """agent_1's credentials: its own kx/1 and scale/1 reach agent_0 (positive control);
    agent_2's kx/2 and scale/2, which would let it stand in the middle of agent 2's key
    exchange or replace agent 2's share, never reach agent_0 or agent_3. An intruder (valid
    user, no policy) cannot read the shares either."""
    endpoint, creds = acl_router
    mine = [kx_key(RUN, 1), scale_key(RUN, 1)]
    theirs = [kx_key(RUN, 2), scale_key(RUN, 2)]
    with (
        _client(endpoint, creds, "agent_1") as a1,
        _client(endpoint, creds, "agent_0") as a0,
        _client(endpoint, creds, "agent_3") as a3,
        _client(endpoint, creds, "intruder") as intruder,
    ):
        for key in theirs:
            a1.publisher(key)  # declared before the subscriptions: it must not learn of them
        for key in mine + theirs:
            for rx in (a0, a3, intruder):
                rx.subscribe(key)
        for key in mine:
            deliver(a1, key, a0, key)
            assert wait_until(lambda key=key: a3.pending(key) >= 5, 5), key
        for _ in range(5):
            for key in theirs:
                a1.put(key, b"forged")
        time.sleep(0.5)  # time for the forged ones to arrive, if they could
        for key in theirs:
            assert a0.pending(key) == 0 and a3.pending(key) == 0, key
        for key in mine + theirs:
            assert intruder.pending(key) == 0, key


@pytest.mark.parametrize(
    "user,password",
    [("agent_0", "wrong-password"), ("nobody", "x"), (None, None)],
    ids=["wrong-password", "unknown-user", "no-credentials"],
)
def test_bad_credentials_are_refused_at_open(acl_router, user, password):
    endpoint, creds = acl_router
    auth = {} if user is None else {"user": user, "password": password}
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        Bus.client(endpoint, name="bad", **auth).open()
    assert time.monotonic() - t0 < 5  # refused at once, not a timeout
    # positive control: the right password for the same user opens
    with Bus.client(endpoint, name="good", user="agent_0", password=creds["agent_0"]):
        pass


def test_router_rejects_a_broken_access_file(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text('{access_control: {enabled: true, default_permission: "maybe"}}')
    port = free_port()
    done = subprocess.run(
        [sys.executable, "-m", "bus.router", "--listen", f"tcp/127.0.0.1:{port}",
         "--access", str(bad)],
        capture_output=True, text=True, timeout=30, env=dict(os.environ),
    )  # fmt: skip
    assert done.returncode == 1
    assert "cannot load access config" in done.stderr


def test_agent_user_names_match_process_names():
    assert agent_user(7) == "agent_7"
    assert users(2, "matrpo") == ["env_server", "agent_0", "agent_1"]
