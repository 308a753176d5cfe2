"""PyTorch: where it is and installing it (install), and the one runtime the learned models
share.

Everything about PyTorch that the learned methods and models share lives here: importing it
(with the sentence a user needs when it is missing), choosing the device, the one rule for
CPU threads, and autocast. :mod:`.install` finds and installs torch itself.
"""

from __future__ import annotations

import os

from ..errors import SDFReconError


def load_torch():
    try:
        import torch
    except ImportError:
        raise SDFReconError("this needs PyTorch, which is not installed in this Python: in "
                            "Blender, Edit > Preferences > Add-ons > SDF Reconstruction > "
                            "Install PyTorch; elsewhere pip install torch (the CPU build is "
                            "enough). Or use a method without it (tangent, poisson).") from None
    return torch


def resolve_device(name: str):
    torch = load_torch()
    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
            return torch.device("mps")
        return torch.device("cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise SDFReconError("device 'cuda' was chosen but this torch has no CUDA device; "
                            "choose CPU (or install a CUDA build of torch).")
    if name == "mps" and not (getattr(torch.backends, "mps", None) is not None
                              and torch.backends.mps.is_available()):
        raise SDFReconError("device 'mps' was chosen but Apple MPS is not available here; "
                            "choose CPU.")
    return torch.device(name)


def bf16_supported(device) -> bool:
    """Whether bfloat16 autocast runs (and is fast) on ``device``."""
    torch = load_torch()
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    if device.type == "cpu":
        try:
            return bool(torch.backends.mkldnn.is_available()
                        and torch.ops.mkldnn._is_mkldnn_bf16_supported())
        except (AttributeError, RuntimeError):
            return False
    return False


def autocast_dtype(precision: str, device):
    """The autocast dtype for ``precision`` ('fp32', 'bf16', 'auto'), or None for float32."""
    torch = load_torch()
    if precision == "fp32":
        return None
    if bf16_supported(device):
        return torch.bfloat16
    return None  # bf16 asked for but unsupported: fall back to float32


def available_cores() -> int:
    """Cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def training_threads(requested: int = 0) -> int:
    """The CPU threads torch trains with: ``requested``, or for 0 one fewer than the cores
    (at least one). Every training step waits for its slowest thread, so a thread whose core
    is busy with anything else (Blender drawing its window, another program) stalls the whole
    step: on a 2-core machine beside one busy process, both presets trained several times
    slower with two threads than with one, while two gained little on the quiet machine
    (bench/threads_bench.py; docs/benchmarks.md, *Neural training by torch threads*)."""
    if requested > 0:
        return int(requested)
    return max(1, available_cores() - 1)


def set_threads(requested: int = 0) -> int:
    torch = load_torch()
    n = training_threads(requested)
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n
