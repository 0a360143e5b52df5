"""Settings for every test process.

torch runs on one thread in the test processes, as in the agent processes
(`RunConfig.torch_threads`). `make test` runs two pytest-xdist workers on two cores; with
torch's default of one thread per core their thread pools fight for the cores whenever
anything else runs: `tests/agent_node/test_gaussian.py` took 76 s with two threads beside the
fig2 sweeps and 5.8 s with one.
"""

from __future__ import annotations

import torch

torch.set_num_threads(1)
