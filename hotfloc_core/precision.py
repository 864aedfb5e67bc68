"""Encoder arithmetic: float32, or bfloat16 autocast where the CPU computes bf16 natively.

``runtime.precision`` (config): 'fp32' (the default), 'bf16' or 'auto'. 'auto' picks bf16 on a
CPU whose flags (Linux ``/proc/cpuinfo``) include ``avx512_bf16`` or ``amx_bf16`` and float32
elsewhere (without those instructions bf16 matmuls are emulated and slower than float32; on CUDA
the choice is unmeasured, so 'auto' keeps float32 there). Only the octree backbone runs under
autocast, its local features cast back to float32; the polar descriptor branch stays float32,
so retrieval and re-ranking are float32's exactly (docs/performance.md "Encoder": ~17 % faster
20k-point encodes on a 2-core AMD EPYC VM with avx512_bf16, local features within cosine
0.99995 of float32).
"""

from __future__ import annotations

import functools
from pathlib import Path

import torch

from hotfloc_core.errors import ConfigError

PRECISIONS = ('auto', 'fp32', 'bf16')
NATIVE_BF16_FLAGS = ('avx512_bf16', 'amx_bf16')


@functools.lru_cache(maxsize=1)
def cpu_flags(path: str = '/proc/cpuinfo') -> frozenset[str]:
    """The CPU feature flags of the first processor in ``path`` (empty where unreadable)."""
    try:
        text = Path(path).read_text(errors='replace')
    except OSError:
        return frozenset()
    for line in text.splitlines():
        key, _, value = line.partition(':')
        if key.strip() == 'flags':
            return frozenset(value.split())
    return frozenset()


def encode_dtype(precision: str, device: str | torch.device = 'cpu',
                 flags: frozenset[str] | None = None) -> torch.dtype | None:
    """Autocast dtype for the encoder (None = plain float32) for ``runtime.precision``.

    ``flags``: CPU flags to decide 'auto' by (default: ``cpu_flags()``)."""
    if precision not in PRECISIONS:
        raise ConfigError(f"runtime.precision: '{precision}' is not one of {list(PRECISIONS)}")
    if precision == 'fp32':
        return None
    if precision == 'bf16':
        return torch.bfloat16
    if torch.device(device).type != 'cpu':
        return None
    flags = cpu_flags() if flags is None else flags
    return torch.bfloat16 if any(f in flags for f in NATIVE_BF16_FLAGS) else None


def describe(dtype: torch.dtype | None) -> str:
    return 'bf16' if dtype == torch.bfloat16 else 'fp32'
