"""epidiff.devices: the device parameter and the CPU description a run's numbers carry."""

from __future__ import annotations

import pytest
import torch

from epidiff.devices import CPU_FLAGS, check_device, cpu_description
from epidiff.errors import ConfigError


def test_cpu_description_names_the_flags_that_change_kernels():
    d = cpu_description()
    assert set(d) == {"model", "flags", "torch_capability", "threads"}
    assert set(d["flags"]) <= set(CPU_FLAGS) and isinstance(d["model"], str) and d["model"]
    assert d["threads"] == torch.get_num_threads()
    assert d["torch_capability"] == torch.backends.cpu.get_cpu_capability()


@pytest.mark.parametrize("bad", ["", "gpu", 3, None])
def test_bad_device_is_named(bad):
    with pytest.raises(ConfigError, match="device"):
        check_device(bad)
