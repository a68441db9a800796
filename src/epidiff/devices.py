"""The one device switch: every notebook's ``device`` parameter, checked before any work.

:func:`check_device` also asks whether this machine can run the device; :func:`check_device_name`
only whether torch reads the name (configurations built on one machine and run on another);
:func:`cpu_description` says which CPU a run's numbers come from.
"""

from __future__ import annotations

import torch

from .errors import ConfigError

__all__ = ["check_device", "check_device_name", "cpu_description"]

#: The CPU features whose presence changes the kernels OpenCV, oneDNN and torch pick (and so the
#: last bits of SIFT, SGBM, convolutions and matrix products).
CPU_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_tile")


def check_device(device: object, name: str = "device") -> str:
    """``device`` as a torch device string, refused early when this machine cannot run it.

    Accepts ``"cpu"``, ``"cuda"`` and ``"cuda:N"``.

    Raises:
        ConfigError: not a device string, or CUDA asked for where torch sees no CUDA device (or
            not that many); the message names the parameter.
    """
    if not isinstance(device, str) or not device.strip():
        raise ConfigError(f"{name}: expected 'cpu', 'cuda' or 'cuda:N', got {device!r}")
    try:
        dev = torch.device(device.strip())
    except (RuntimeError, TypeError):
        raise ConfigError(f"{name}: expected 'cpu', 'cuda' or 'cuda:N', got {device!r}") from None
    if dev.type == "cpu":
        return "cpu"
    if dev.type != "cuda":
        raise ConfigError(f"{name}: expected 'cpu', 'cuda' or 'cuda:N', got {device!r}")
    if not torch.cuda.is_available():
        raise ConfigError(
            f"{name}: {device!r} was asked for, but torch finds no CUDA device on this machine "
            f"(torch {torch.__version__}, CUDA build: {torch.version.cuda or 'no'}); "
            "run with device 'cpu' or on a machine with a GPU"
        )
    if dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ConfigError(
            f"{name}: {device!r} was asked for, but this machine has {torch.cuda.device_count()} CUDA device(s)"
        )
    return str(dev)


def check_device_name(device: object, name: str, str_only: bool = True) -> None:
    """ConfigError naming ``name`` unless ``torch.device(device)`` reads ``device``; no availability check.

    ``str_only``: refuse anything but a string first (else whatever ``torch.device`` takes passes,
    e.g. a ``torch.device``).
    """
    if str_only and not isinstance(device, str):
        raise ConfigError(f"{name}: expected a torch device string, got {device!r}")
    try:
        torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ConfigError(f"{name}: {device!r} is not a torch device ({e})") from None


def cpu_description() -> dict[str, object]:
    """The CPU a run's numbers come from: model name, which of :data:`CPU_FLAGS` it reports
    (``/proc/cpuinfo``; empty where there is none), torch's CPU capability and intra-op threads.

    Two runs of one commit give the same bits on the same description; where the flags differ,
    float results may differ in their last bits, and a training run can end elsewhere.
    """
    import platform

    model, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                key, _, value = line.partition(":")
                if key.strip() == "model name":
                    model = value.strip()
                elif key.strip() == "flags":
                    flags = set(value.split())
                    break
    except OSError:
        pass
    return {
        "model": model,
        "flags": [f for f in CPU_FLAGS if f in flags],
        "torch_capability": torch.backends.cpu.get_cpu_capability(),
        "threads": torch.get_num_threads(),
    }
