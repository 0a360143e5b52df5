"""Shared message factories for the bus tests."""

import numpy as np

from bus import ActionMsg, CtlMsg, KxMsg, LinkMsg, ObsMsg, ScaleMsg

B, D, N, M = 4, 14, 3, 10


def make_obs(seed: int = 0, b: int = B) -> ObsMsg:
    rng = np.random.default_rng(seed)
    return ObsMsg(
        iteration=2,
        step=17,
        obs=rng.standard_normal((b, D)).astype(np.float32),
        reward=rng.standard_normal(b).astype(np.float32),
        terminated=rng.random(b) < 0.5,
        truncated=rng.random(b) < 0.5,
        final_obs=rng.standard_normal((b, D)).astype(np.float32),
        last_action=rng.integers(-1, 5, size=(b, N)),
    )


def make_action(seed: int = 0, sender: int = 1) -> ActionMsg:
    rng = np.random.default_rng(seed)
    return ActionMsg(iteration=2, step=17, sender=sender, action=rng.integers(0, 5, size=B))


def make_link(seed: int = 0, sender: int = 0, n: int = N, m: int = M) -> LinkMsg:
    rng = np.random.default_rng(seed)
    return LinkMsg(
        iteration=2,
        activation=5,
        sender=sender,
        edge=(0, 1),
        r=rng.standard_normal((n, m)).astype(np.float32),
    )


def make_kx(seed: int = 0, sender: int = 1) -> KxMsg:
    rng = np.random.default_rng(seed)
    return KxMsg(iteration=2, sender=sender, public_key=rng.integers(0, 256, 32, dtype=np.uint8))


def make_scale(seed: int = 0, sender: int = 1, n: int = N) -> ScaleMsg:
    rng = np.random.default_rng(seed)
    return ScaleMsg(
        iteration=2,
        sender=sender,
        share=rng.integers(0, 256, 16, dtype=np.uint8),
        tags=rng.integers(0, 256, (n, 16), dtype=np.uint8),
    )


def make_ctl() -> CtlMsg:
    return CtlMsg.start({"task": "navigation", "agents": 3, "beta": 1.0, "x": [1, None]}, "test")


def all_samples() -> list:
    """One message of each type."""
    return [make_obs(), make_action(), make_link(), make_kx(), make_scale(), make_ctl()]
