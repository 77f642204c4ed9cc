"""tensorpipe.machine: the benchmark line and the scoped torch thread count."""

from __future__ import annotations

import pytest
import torch

from handtraj.tensorpipe.machine import describe_machine, torch_threads


def test_torch_threads_is_scoped_and_restored_on_errors():
    before = torch.get_num_threads()
    with torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    with pytest.raises(RuntimeError), torch_threads(1):
        raise RuntimeError("inside")
    assert torch.get_num_threads() == before
    with torch_threads(None):
        assert torch.get_num_threads() == before
    with pytest.raises(ValueError), torch_threads(0):
        pass


def test_describe_machine_names_cores_load_and_torch():
    line = describe_machine()
    assert "logical cores" in line and "load average" in line and f"torch {torch.__version__}" in line
