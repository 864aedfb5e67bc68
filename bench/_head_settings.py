"""``--head KEY=VALUE`` overrides of the registration head's inference settings (benchmarks)."""

from __future__ import annotations


def apply_head_settings(head, items: list[str]) -> None:
    """Set each ``KEY=VALUE`` (a ``model.registration`` name) on the head, typed as the current
    value; ``sinkhorn_iterations`` goes to its optimal-transport layer."""
    for item in items:
        key, _, value = item.partition('=')
        target = head.optimal_transport if key == 'sinkhorn_iterations' else head
        attr = 'iterations' if key == 'sinkhorn_iterations' else key
        if not hasattr(target, attr):
            raise SystemExit(f'--head: the registration head has no setting {key!r}')
        setattr(target, attr, type(getattr(target, attr))(value))
