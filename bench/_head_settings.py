"""``KEY=VALUE`` overrides for benchmarks: the registration head's inference settings
(``--head``) and dotted config keys (``--set refine.hypotheses=0``)."""

from __future__ import annotations


def set_typed(target, attr: str, value: str, what: str) -> None:
    """``target.attr = value`` typed as the current value (booleans as true / false)."""
    if not hasattr(target, attr):
        raise SystemExit(f'{what}: no setting {attr!r}')
    current = getattr(target, attr)
    if isinstance(current, bool):      # bool('false') is True: parse the word
        if value.lower() not in ('true', 'false', '1', '0'):
            raise SystemExit(f'{what}: {attr} takes true or false, not {value!r}')
        setattr(target, attr, value.lower() in ('true', '1'))
    else:
        setattr(target, attr, type(current)(value))


def apply_head_settings(head, items: list[str]) -> None:
    """Set each ``KEY=VALUE`` (a ``model.registration`` name) on the head;
    ``sinkhorn_iterations`` goes to its optimal-transport layer."""
    for item in items:
        key, _, value = item.partition('=')
        target = head.optimal_transport if key == 'sinkhorn_iterations' else head
        attr = 'iterations' if key == 'sinkhorn_iterations' else key
        set_typed(target, attr, value, '--head')


def apply_config_settings(cfg, items: list[str]) -> None:
    """Set each dotted ``SECTION.KEY=VALUE`` (e.g. ``refine.hypotheses=0``) on a config tree."""
    for item in items:
        key, _, value = item.partition('=')
        *path, attr = key.split('.')
        target = cfg
        for part in path:
            if not hasattr(target, part):
                raise SystemExit(f'--set: the config has no section {part!r} (in {key!r})')
            target = getattr(target, part)
        set_typed(target, attr, value, f'--set {key}')
