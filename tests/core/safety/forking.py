"""Shared by the kernel tests: a filter call in a forked child (whose parent's threads, its
OpenMP team or its thread pool, do not survive the fork) must answer, and answer the same."""

from __future__ import annotations

import os
import signal
import time

import pytest
import torch

from parallelcbf_core.safety import DualBarrierCBF
from parallelcbf_core.types import SafetyState


def assert_a_forked_child_answers_alike(cbf: DualBarrierCBF, u: torch.Tensor,
                                        state: SafetyState, threads: int = 2) -> None:
    """With ``threads`` torch threads, the parent filters once (its pool exists then), forks,
    and the child must return the same action within 60 s (a pool without threads never
    answers: the child is killed and the test fails)."""
    saved = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        expected = cbf.filter_action(None, u, state).action
        pid = os.fork()
        if pid == 0:  # the child: exit 0 only if the filter answers, and answers the same
            same = False
            try:
                same = torch.equal(cbf.filter_action(None, u, state).action, expected)
            finally:
                os._exit(0 if same else 1)
        deadline = time.monotonic() + 60
        while (done := os.waitpid(pid, os.WNOHANG))[0] == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        if done[0] == 0:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            pytest.fail("the forked child's filter call hung")
    finally:
        torch.set_num_threads(saved)
    assert os.waitstatus_to_exitcode(done[1]) == 0
