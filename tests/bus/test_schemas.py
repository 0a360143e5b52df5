"""Message encoding round trips and validation failures (no network)."""

import logging

import msgpack
import numpy as np
import pytest
from bus_factories import (
    B,
    D,
    M,
    N,
    all_samples,
    make_action,
    make_kx,
    make_link,
    make_obs,
    make_scale,
)

from bus import (
    SCHEMA_VERSION,
    ActionMsg,
    CtlMsg,
    DecodeError,
    DropCounter,
    KxMsg,
    LinkMsg,
    ObsMsg,
    ScaleMsg,
    decode,
    encode,
)


def _raw(msg) -> dict:
    return msgpack.unpackb(encode(msg), raw=False)


def _pack(d: dict) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def _reason(payload, expect, **kw) -> str:
    with pytest.raises(DecodeError) as info:
        decode(payload, expect, **kw)
    return info.value.reason


@pytest.mark.parametrize("msg", all_samples(), ids=lambda m: type(m).__name__)
def test_roundtrip_each_type(msg):
    out = decode(encode(msg), type(msg))
    assert out == msg
    assert type(out).decode(encode(msg)) == msg


def test_roundtrip_preserves_arrays_exactly():
    msg = make_obs(3)
    out = decode(encode(msg), ObsMsg)
    assert out.obs.dtype == np.float32 and out.obs.shape == (B, D)
    assert out.last_action.dtype == np.int64 and out.last_action.shape == (B, N)
    assert out.terminated.dtype == np.bool_
    np.testing.assert_array_equal(out.final_obs, msg.final_obs)
    assert out.obs.flags.writeable  # a copy, not a view on the payload
    assert out != make_obs(4)


def test_wire_format_is_versioned_and_raw_little_endian():
    raw = _raw(make_link())
    assert raw["v"] == SCHEMA_VERSION and raw["kind"] == "link"
    assert raw["r"]["dtype"] == "<f4" and raw["r"]["shape"] == [N, M]
    assert raw["r"]["data"] == make_link().r.astype("<f4").tobytes()
    assert raw["edge"] == [0, 1]


def test_secure_sum_messages_carry_raw_bytes_of_fixed_sizes():
    msg = make_scale()
    raw = _raw(msg)
    assert raw["share"] == {"dtype": "|u1", "shape": [16], "data": msg.share.tobytes()}
    assert raw["tags"]["shape"] == [N, 16] and set(raw) == {"v", "kind", "iteration", "sender",
                                                             "share", "tags"}  # fmt: skip
    assert decode(encode(msg), ScaleMsg, shape={"tags": (N, 16)}) == msg
    assert _reason(encode(msg), ScaleMsg, shape={"tags": (N + 1, 16)}) == "shape"
    assert _raw(make_kx())["public_key"]["shape"] == [32]
    for field, bad in (("share", np.zeros(15, np.uint8)), ("share", np.zeros(17, np.uint8)),
                       ("tags", np.zeros((N, 15), np.uint8))):  # fmt: skip
        raw = _raw(msg)
        raw[field] = {"dtype": "|u1", "shape": list(bad.shape), "data": bad.tobytes()}
        assert _reason(_pack(raw), ScaleMsg) == "shape", field
    raw = _raw(make_kx())
    raw["public_key"] = {"dtype": "|u1", "shape": [31], "data": bytes(31)}
    assert _reason(_pack(raw), KxMsg) == "shape"
    raw = _raw(make_kx())
    raw["public_key"]["dtype"] = "<u2"
    assert _reason(_pack(raw), KxMsg) == "dtype"
    # a sender without a row in the tags
    assert decode(encode(make_scale(sender=N - 1)), ScaleMsg).sender == N - 1
    with pytest.raises(DecodeError) as info:
        make_scale(sender=N, n=N)
    assert info.value.reason == "sender"
    # the old running sum (schema 2) is not a share
    old = {
        "v": SCHEMA_VERSION,
        "kind": "scale",
        "iteration": 0,
        "sender": 0,
        "value": 1.0,
        "hop": 0,
    }
    assert _reason(_pack(old), ScaleMsg) == "missing_field"


@pytest.mark.parametrize(
    "msg",
    [CtlMsg.stop("env"), CtlMsg.error("agent 2 died", "launcher"), CtlMsg.done(7, "env")],
)
def test_ctl_ops(msg):
    assert decode(encode(msg), CtlMsg) == msg


def test_constructor_casts_safely_and_rejects_unsafe():
    msg = ActionMsg(iteration=0, step=0, sender=0, action=np.array([1, 2], dtype=np.int32))
    assert msg.action.dtype == np.int64
    # floats are box actions, (B, d): never truncated to choices
    with pytest.raises(DecodeError) as info:
        ActionMsg(iteration=0, step=0, sender=0, action=np.array([1.0, 2.0]))
    assert info.value.reason == "shape"
    box = ActionMsg(iteration=0, step=0, sender=0, action=np.ones((2, 3)))
    assert box.action.dtype == np.float32 and box.action.shape == (2, 3)
    with pytest.raises(DecodeError) as info:
        ActionMsg(iteration=0, step=0, sender=0, action=np.array(["a", "b"]))
    assert info.value.reason == "dtype"
    with pytest.raises(DecodeError) as info:
        ActionMsg(iteration=0, step=0, sender=0, action=np.array([[np.nan]]))
    assert info.value.reason == "non_finite"
    with pytest.raises(DecodeError) as info:
        make_link().__class__(iteration=0, activation=0, sender=2, edge=(0, 1), r=np.zeros((1, 1)))
    assert info.value.reason == "sender"
    with pytest.raises(DecodeError):
        CtlMsg("start", body={"config": {"x": object()}})
    with pytest.raises(DecodeError):
        CtlMsg("launch")


def test_box_actions_round_trip_and_a_receiver_can_insist_on_one_kind():
    action = np.arange(6, dtype=np.float32).reshape(3, 2) - 2.5  # negative floats are fine
    msg = ActionMsg(iteration=1, step=2, sender=0, action=action, chunk=0)
    back = decode(msg.encode(), ActionMsg, shape={"action": (3, 2)}, dtypes={"action": "<f4"})
    assert back == msg and back.action.dtype == np.float32
    with pytest.raises(DecodeError) as info:  # a discrete run's server
        decode(msg.encode(), ActionMsg, dtypes={"action": "<i8"})
    assert info.value.reason == "dtype"
    ints = ActionMsg(iteration=1, step=2, sender=0, action=np.array([0, 1, 2]))
    with pytest.raises(DecodeError) as info:  # a box run's server
        decode(ints.encode(), ActionMsg, dtypes={"action": "<f4"})
    assert info.value.reason == "dtype"
    obs = ObsMsg(1, 2, np.zeros((3, 4)), np.zeros(3), np.zeros(3, bool), np.zeros(3, bool),
                 np.zeros((3, 4)), np.zeros((3, 2, 5)) - 1.5)  # fmt: skip
    assert decode(obs.encode(), ObsMsg, shape={"last_action": (3, 2, 5)}) == obs


# ---------------------------------------------------------------- malformed input


@pytest.mark.parametrize(
    "payload",
    [b"", b"\xc1", b"\xff\x00garbage", bytes(range(256)), _pack([1, 2, 3]), _pack(7), "text"],
)
def test_garbage(payload):
    assert _reason(payload, LinkMsg) == "garbage"


@pytest.mark.parametrize(
    "v",
    [0, SCHEMA_VERSION - 1, SCHEMA_VERSION + 1, str(SCHEMA_VERSION), None, float(SCHEMA_VERSION)],
)
def test_wrong_version(v):
    raw = _raw(make_link())
    raw["v"] = v
    assert _reason(_pack(raw), LinkMsg) == "version"
    del raw["v"]
    assert _reason(_pack(raw), LinkMsg) == "version"


def test_wrong_kind():
    assert _reason(encode(make_action()), LinkMsg) == "kind"
    raw = _raw(make_link())
    raw["kind"] = "lnk"
    assert _reason(_pack(raw), LinkMsg) == "kind"


def test_missing_and_extra_fields():
    raw = _raw(make_link())
    del raw["activation"]
    assert _reason(_pack(raw), LinkMsg) == "missing_field"
    raw = _raw(make_link())
    raw["y"] = raw["r"]
    assert _reason(_pack(raw), LinkMsg) == "extra_field"


@pytest.mark.parametrize("dtype", ["<f8", ">f4", "<i4", "|b1", "O"])
def test_wrong_dtype(dtype):
    raw = _raw(make_link())
    raw["r"]["dtype"] = dtype
    assert _reason(_pack(raw), LinkMsg) == "dtype"


def test_wrong_dtype_bytes_that_would_fit():
    raw = _raw(make_link(n=N, m=M))
    r64 = np.zeros((N, M // 2), dtype="<f8")
    raw["r"] = {"dtype": "<f8", "shape": [N, M // 2], "data": r64.tobytes()}
    assert _reason(_pack(raw), LinkMsg) == "dtype"


def test_wrong_shape_against_expected():
    payload = encode(make_link(n=N, m=M))
    assert decode(payload, LinkMsg, shape={"r": (N, M)}).r.shape == (N, M)
    assert decode(payload, LinkMsg, shape={"r": (N, None)}).r.shape == (N, M)
    assert _reason(payload, LinkMsg, shape={"r": (N, M + 1)}) == "shape"
    assert _reason(payload, LinkMsg, shape={"r": (N,)}) == "shape"


@pytest.mark.parametrize(
    "shape",
    [[N, M + 1], [N * M], [N, M, 1], [-1, M], "3x10", [N, 1.5]],
)
def test_wrong_shape_on_the_wire(shape):
    raw = _raw(make_link())
    raw["r"]["shape"] = shape
    assert _reason(_pack(raw), LinkMsg) == "shape"


def test_truncated_data():
    raw = _raw(make_link())
    raw["r"]["data"] = raw["r"]["data"][:-4]
    assert _reason(_pack(raw), LinkMsg) == "shape"


def test_inconsistent_obs_rows():
    raw = _raw(make_obs())
    short = make_obs(b=B - 1)
    raw["reward"] = _raw(short)["reward"]
    assert _reason(_pack(raw), ObsMsg) == "shape"


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_array(bad):
    raw = _raw(make_link())
    r = make_link().r.copy()
    r[1, 3] = bad
    raw["r"]["data"] = r.astype("<f4").tobytes()
    assert _reason(_pack(raw), LinkMsg) == "non_finite"


def test_non_finite_in_obs_and_final_obs():
    raw = _raw(make_obs())
    fo = make_obs().final_obs.copy()
    fo[0, 0] = np.nan
    raw["final_obs"]["data"] = fo.tobytes()
    assert _reason(_pack(raw), ObsMsg) == "non_finite"


def test_unknown_sender():
    payload = encode(make_action(sender=4))
    assert decode(payload, ActionMsg, senders={0, 1, 2, 3, 4}).sender == 4
    assert _reason(payload, ActionMsg, senders={0, 1, 2}) == "sender"
    link = encode(make_link(sender=1))
    assert _reason(link, LinkMsg, senders={0}) == "sender"
    raw = _raw(make_link())
    raw["sender"] = 2  # not an endpoint of edge (0, 1)
    assert _reason(_pack(raw), LinkMsg) == "sender"


def test_stale_iteration_or_activation():
    payload = encode(make_link())  # iteration 2, activation 5
    assert decode(payload, LinkMsg, match={"iteration": 2, "activation": 5}).activation == 5
    assert _reason(payload, LinkMsg, match={"iteration": 3}) == "stale"
    assert _reason(payload, LinkMsg, match={"iteration": 2, "activation": 4}) == "stale"


@pytest.mark.parametrize(
    "name, value, reason",
    [
        ("iteration", "2", "type"),
        ("iteration", True, "type"),
        ("iteration", -1, "value"),
        ("edge", [1, 0], "value"),
        ("edge", [0, 1, 2], "type"),
        ("r", b"raw", "type"),
        ("r", {"dtype": "<f4", "shape": [1, 1]}, "type"),
    ],
)
def test_field_types(name, value, reason):
    raw = _raw(make_link())
    raw[name] = value
    assert _reason(_pack(raw), LinkMsg) == reason


def test_ctl_body_validation():
    raw = _raw(CtlMsg.error("boom"))
    raw["body"] = {}
    assert _reason(_pack(raw), CtlMsg) == "missing_field"
    raw["op"] = "reboot"
    assert _reason(_pack(raw), CtlMsg) == "value"
    raw = _raw(CtlMsg.stop())
    raw["body"] = {"obs": [1.0]}
    assert _reason(_pack(raw), CtlMsg) == "extra_field"


# ---------------------------------------------------------------- drop counter


def test_drop_counter_counts_and_logs(caplog):
    drops = DropCounter("agent-0")
    good = encode(make_link())
    nan = _raw(make_link())
    nan["r"]["data"] = np.full((N, M), np.nan, dtype="<f4").tobytes()
    with caplog.at_level(logging.WARNING, logger="bus"):
        assert drops.decode(good, LinkMsg, key="k") == make_link()
        assert drops.decode(b"\x00\x01garbage", LinkMsg, key="k/1") is None
        assert drops.decode(b"\xc1", LinkMsg) is None
        assert drops.decode(_pack(nan), LinkMsg) is None
        assert drops.decode(good, LinkMsg, senders={1}) is None
    assert drops.counts == {"garbage": 2, "non_finite": 1, "sender": 1}
    assert drops.total == 4
    records = [r for r in caplog.records if r.name == "bus"]
    assert len(records) == 4
    assert all(r.levelno == logging.WARNING for r in records)
    assert "k/1" in records[0].getMessage() and "agent-0" in records[0].getMessage()


def test_chunk_travels_and_defaults_to_zero():
    obs, action = make_obs(), make_action(1)
    assert decode(encode(obs), ObsMsg).chunk == 0 == decode(encode(action), ActionMsg).chunk
    raw = _raw(action)
    raw["chunk"] = 3
    assert decode(_pack(raw), ActionMsg).chunk == 3
    raw["chunk"] = -1
    assert _reason(_pack(raw), ActionMsg) == "value"
    del raw["chunk"]
    assert _reason(_pack(raw), ActionMsg) == "missing_field"
    assert _reason(encode(obs), ObsMsg, match={"chunk": 1}) == "stale"
