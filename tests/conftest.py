"""Suite-wide settings for running the tests in parallel (``pytest -n auto``, pytest-xdist).

Each xdist worker is a process of its own with torch's default thread pool, which has as many threads as
the machine has cores: two workers on two cores would then run four compute threads and slow each other
down. A worker takes one thread (the tests that need more set it themselves with
``components.loops.torch_threads``); a serial run (no xdist) keeps torch's default.

Tests that start worker processes or a local Ray instance (``--collector multi|ray``) carry
``@pytest.mark.xdist_group("worker_processes")``: with ``--dist loadgroup`` they run one after another in
one xdist worker, so that two Ray instances never start side by side on the same machine.
"""

import os

import torch


def pytest_configure(config):
    if os.environ.get("PYTEST_XDIST_WORKER"):
        torch.set_num_threads(1)
