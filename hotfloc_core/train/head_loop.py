"""One optimiser step of a head-only fine-tune, with the per-step record both loops keep."""

from __future__ import annotations

import torch


def step_and_record(opt: torch.optim.Optimizer, sched, loss: torch.Tensor, step: int,
                    module: torch.nn.Module, eval_fn=None, eval_every: int = 0) -> dict:
    """Backward + optimiser + scheduler step; returns {'step', 'loss'} plus 'eval' =
    ``eval_fn(module)`` (module in eval mode) every ``eval_every`` steps."""
    opt.zero_grad()
    loss.backward()
    opt.step()
    sched.step()
    rec = {'step': step + 1, 'loss': float(loss.detach())}
    if eval_fn is not None and eval_every and (step + 1) % eval_every == 0:
        module.eval()
        rec['eval'] = eval_fn(module)
    return rec
