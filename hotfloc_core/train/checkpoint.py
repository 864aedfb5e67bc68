"""Resumable training checkpoints in safetensors (no pickle).

One file holds: model tensors (``model.<name>``), Adam state tensors (``optim.<param>.<key>``),
the torch CPU RNG state (``rng.torch``), and JSON metadata: progress (stage, epoch, step, ...),
optimiser param groups and scalar state, the numpy generator state and the model config.
Writes are atomic (temporary file + rename).
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from hotfloc_core.errors import ModelError

log = logging.getLogger(__name__)

FORMAT = 'hotfloc-train-checkpoint-v1'


@dataclass
class Checkpoint:
    """What ``load_checkpoint`` returns besides loading the model weights in place."""

    progress: dict[str, Any]
    optimizer_state: dict[str, Any]
    numpy_rng_state: dict[str, Any]
    torch_rng_state: torch.Tensor
    model_config: dict[str, Any]
    param_names: list[str] | None = None


def save_checkpoint(path: str | Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                    progress: dict[str, Any], rng: np.random.Generator,
                    model_config: dict[str, Any] | None = None,
                    param_names: list[str] | None = None) -> None:
    """Atomically write model, optimiser, RNG states and ``progress`` (JSON-able) to ``path``.

    ``param_names``: the model parameter name of each optimiser parameter index, so the Adam
    state can be re-mapped by name when the model gains or loses tensors.
    """
    tensors: dict[str, torch.Tensor] = {}
    for name, t in model.state_dict().items():
        tensors[f'model.{name}'] = t.detach().cpu().clone().contiguous()
    opt = optimizer.state_dict()
    scalars: dict[str, dict[str, Any]] = {}
    for pid, st in opt['state'].items():
        for key, value in st.items():
            if torch.is_tensor(value):
                tensors[f'optim.{pid}.{key}'] = value.detach().cpu().clone().contiguous()
            else:
                scalars.setdefault(str(pid), {})[key] = value
    tensors['rng.torch'] = torch.get_rng_state().clone()
    meta = {
        'format': FORMAT,
        'progress': progress,
        'param_groups': opt['param_groups'],
        'optim_scalars': scalars,
        'numpy_rng': rng.bit_generator.state,
        'model_config': model_config or {},
        'param_names': param_names,
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + '.tmp')
    save_file(tensors, str(tmp), metadata={'hotfloc_checkpoint': json.dumps(meta)})
    os.replace(tmp, path)


def load_checkpoint(path: str | Path, model: torch.nn.Module,
                    device: str | torch.device = 'cpu', strict: bool = True) -> Checkpoint:
    """Load model weights in place and return the rest of the checkpoint.

    ``strict=False`` loads only the tensors whose name and shape match (e.g. after a head's
    architecture changed) and keeps the model's own values for the rest.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelError(f'{path}: checkpoint not found')
    try:
        with safe_open(str(path), framework='pt', device=str(device)) as fh:
            meta_text = (fh.metadata() or {}).get('hotfloc_checkpoint')
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}
    except Exception as exc:  # safetensors raises several exception types on corrupt files
        raise ModelError(f'{path}: unreadable checkpoint ({exc})') from exc
    if not meta_text:
        raise ModelError(f'{path}: not a hotfloc training checkpoint (no metadata)')
    meta = json.loads(meta_text)
    if meta.get('format') != FORMAT:
        raise ModelError(f'{path}: unknown checkpoint format {meta.get("format")!r}')
    model_state = {k[len('model.'):]: v for k, v in tensors.items() if k.startswith('model.')}
    if not strict:
        load_matching_state(model, model_state, path)
        model_state = model.state_dict()
    own = model.state_dict()
    missing = (set(own) ^ set(model_state)) | {
        k for k, v in model_state.items() if k in own and own[k].shape != v.shape}
    if missing:
        raise ModelError(f'{path}: checkpoint does not match the model ({len(missing)} tensors '
                         f'differ, e.g. {sorted(missing)[:3]})')
    model.load_state_dict(model_state, strict=True)
    state: dict[int, dict[str, Any]] = {}
    for k, v in tensors.items():
        if k.startswith('optim.'):
            _, pid, key = k.split('.', 2)
            state.setdefault(int(pid), {})[key] = v
    for pid, scal in meta['optim_scalars'].items():
        state.setdefault(int(pid), {}).update(scal)
    return Checkpoint(
        progress=meta['progress'],
        optimizer_state={'state': state, 'param_groups': meta['param_groups']},
        numpy_rng_state=meta['numpy_rng'],
        torch_rng_state=tensors['rng.torch'].cpu(),
        model_config=meta.get('model_config', {}),
        param_names=meta.get('param_names'),
    )


def load_matching_state(model: torch.nn.Module, state: dict[str, torch.Tensor],
                        source: str | Path) -> int:
    """Copy into ``model`` the tensors of ``state`` whose name and shape match; the others keep
    the model's values (logged). Returns how many tensors were taken."""
    own = model.state_dict()
    usable = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    if len(usable) < len(own):
        log.warning('%s: partial load, %d of %d model tensors taken', source, len(usable),
                    len(own))
    own.update(usable)
    model.load_state_dict(own)
    return len(usable)


def restore_rng(ckpt: Checkpoint) -> np.random.Generator:
    """Set the torch CPU RNG and return a numpy generator in the checkpointed state."""
    torch.set_rng_state(ckpt.torch_rng_state.to(torch.uint8))
    rng = np.random.default_rng()
    rng.bit_generator.state = ckpt.numpy_rng_state
    return rng


def remap_optimizer_state(optimizer: torch.optim.Optimizer, names: list[str],
                          ckpt: Checkpoint) -> int:
    """Load the checkpoint's Adam state into ``optimizer`` by parameter name (``names`` = the
    name of each of its parameter indices); skips unknown names and shape changes. Returns how
    many parameter states were restored."""
    current = optimizer.state_dict()
    if ckpt.param_names is None:
        if len(ckpt.optimizer_state['state']) and \
                len(names) != sum(len(g['params']) for g in ckpt.optimizer_state['param_groups']):
            return 0
        optimizer.load_state_dict(ckpt.optimizer_state)
        return len(ckpt.optimizer_state['state'])
    params = [p for g in optimizer.param_groups for p in g['params']]
    new_index = {n: i for i, n in enumerate(names)}
    state = {}
    for old_i, st in ckpt.optimizer_state['state'].items():
        j = new_index.get(ckpt.param_names[int(old_i)])
        if j is None:
            continue
        shapes_ok = all(v.shape == params[j].shape for v in st.values()
                        if torch.is_tensor(v) and v.ndim > 0)
        if shapes_ok:
            state[j] = st
    current['state'] = state
    optimizer.load_state_dict(current)
    return len(state)
