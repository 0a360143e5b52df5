"""A real MATRPO training through the launcher with the embedded router's authentication and
access policy on (the default): it completes, learns exactly what the in-process reference
learns (so the policy dropped nothing the algorithm needs), and keeps its secrets off command
lines. Marked slow (~30 s): the default suite's multi-process runs
(`test_multiprocess.py`) go through the same authenticated router and check that it is on."""

from __future__ import annotations

import stat

import pytest
import torch

from bus.access import PASSWORDS_FILE

from .cluster import SMALL, launch, processes_mentioning, run_to_end
from .test_multiprocess import N, checkpoint_params, inprocess_params


@pytest.mark.slow
def test_training_with_authentication_and_access_control(tmp_path):
    run_dir = tmp_path / "auth"
    code, out = run_to_end(launch(run_dir, *SMALL, "--topology", "line"))
    assert code == 0, out
    assert "(authenticated, access control)" in out
    router_log = (run_dir / "logs" / "router.log").read_text()
    assert "access control on (default deny" in router_log and "authentication on" in router_log
    creds = run_dir / "credentials"
    assert stat.S_IMODE((creds / PASSWORDS_FILE).stat().st_mode) == 0o600
    secrets = [line.split(":", 1)[1] for line in (creds / PASSWORDS_FILE).read_text().split()]
    assert len(secrets) == N + 1
    assert not any(s in out for s in secrets)  # the launcher's output shows every command line
    reference = inprocess_params(run_dir)
    for q in range(N):
        theta, state = checkpoint_params(run_dir, q)
        assert state["iteration"] == 2
        assert torch.allclose(theta, reference[q], atol=1e-5, rtol=0), q
    assert processes_mentioning(str(run_dir)) == []
