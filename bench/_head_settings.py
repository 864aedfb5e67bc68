"""``--head KEY=VALUE`` overrides of the registration head's inference settings (benchmarks)."""

from __future__ import annotations


def apply_head_settings(head, items: list[str]) -> None:
    """Set each ``KEY=VALUE`` (a ``model.registration`` name) on the head, typed as the current
    value (booleans as true / false); ``sinkhorn_iterations`` goes to its optimal-transport
    layer."""
    for item in items:
        key, _, value = item.partition('=')
        target = head.optimal_transport if key == 'sinkhorn_iterations' else head
        attr = 'iterations' if key == 'sinkhorn_iterations' else key
        if not hasattr(target, attr):
            raise SystemExit(f'--head: the registration head has no setting {key!r}')
        current = getattr(target, attr)
        if isinstance(current, bool):      # bool('false') is True: parse the word
            if value.lower() not in ('true', 'false', '1', '0'):
                raise SystemExit(f'--head: {key} takes true or false, not {value!r}')
            setattr(target, attr, value.lower() in ('true', '1'))
        else:
            setattr(target, attr, type(current)(value))
