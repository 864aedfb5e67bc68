"""ROS parameters generated from the core config tree (``hotfloc_core.config.HotflocConfig``).

Naming: every leaf of the tree is one parameter under its dotted path (``accept.min_inliers``,
``retrieval.top_k``, ``runtime.device``, ``reranker``), except the ``node`` section, whose leaves
are the node's own wiring and are declared without the prefix (``map_path``, ``weights``,
``cloud_topic``, ``map_frame``, ``reliability``, ``publish_rate_limit``, ``input_mode``, ...).
A ROS YAML file may nest them (``accept: {min_inliers: 12}``); rclpy flattens nesting into dots.

Values are validated by the core (``config_base.from_dict`` / ``set_dotted``), so ROS rejects a
bad value at set time with the same message the CLI gives (dotted path, unit, range). Parameters
that need a restart (model, runtime, topics, QoS) are declared read-only.
"""

from __future__ import annotations

import array
from dataclasses import dataclass
from typing import Any

from hotfloc_core.config import HotflocConfig
from hotfloc_core.config_base import field_meta, flatten, from_dict, set_dotted, to_dict
from hotfloc_core.errors import ConfigError

NODE_SECTION = 'node'

# Sections the node never reads (offline tools only): not declared as parameters.
NOT_NODE_PARAMETERS = ('train.', 'build.', 'eval.', 'sim.', 'simulate.', 'bench.')
# Dotted config paths (or prefixes ending in '.') that cannot change while the node runs.
READ_ONLY = (
    'model.', 'runtime.', 'node.weights', 'node.cloud_topic',
    'node.odom_topic', 'node.reliability', 'node.input_mode', 'node.pipelined',
)
# Changing these requires the Localiser to be rebuilt (the worker does it before the next submap).
LOCALISER_SECTIONS = ('reranker', 'aerial_reranker', 'preprocess.', 'sgv.', 'msgv.',
                      'retrieval.', 'accept.', 'refine.')


@dataclass(frozen=True)
class ParamSpec:
    """One ROS parameter and the config leaf it stands for."""

    name: str
    dotted: str
    default: Any
    description: str
    read_only: bool


def ros_name(dotted: str) -> str:
    """Config dotted path -> ROS parameter name (``node.map_path`` -> ``map_path``)."""
    prefix = NODE_SECTION + '.'
    return dotted[len(prefix):] if dotted.startswith(prefix) else dotted


def _matches(dotted: str, patterns: tuple[str, ...]) -> bool:
    return any(dotted == p or (p.endswith('.') and dotted.startswith(p)) for p in patterns)


def is_read_only(dotted: str) -> bool:
    return _matches(dotted, READ_ONLY)


def needs_localiser_rebuild(dotted: str) -> bool:
    return _matches(dotted, LOCALISER_SECTIONS)


def _describe(dotted: str) -> str:
    _, meta = field_meta(HotflocConfig, dotted)
    parts = [meta.get('doc') or dotted]
    if meta.get('unit'):
        parts.append(f"unit {meta['unit']}")
    if meta.get('lo') is not None or meta.get('hi') is not None:
        lo = '' if meta.get('lo') is None else meta['lo']
        hi = '' if meta.get('hi') is None else meta['hi']
        parts.append(f'range [{lo}, {hi}]')
    if meta.get('choices'):
        parts.append('one of ' + '|'.join(map(str, meta['choices'])))
    return '; '.join(parts)


def parameter_specs(cfg: HotflocConfig | None = None) -> list[ParamSpec]:
    """One ParamSpec per config leaf, defaults taken from ``cfg`` (default: HotflocConfig())."""
    cfg = cfg if cfg is not None else HotflocConfig()
    specs = []
    for dotted, value in flatten(cfg).items():
        if _matches(dotted, NOT_NODE_PARAMETERS):
            continue
        specs.append(ParamSpec(ros_name(dotted), dotted, value, _describe(dotted),
                               is_read_only(dotted)))
    return specs


def spec_by_name(specs: list[ParamSpec]) -> dict[str, ParamSpec]:
    return {s.name: s for s in specs}


def plain_value(value: Any) -> Any:
    """A ROS parameter value -> plain Python (arrays become lists)."""
    if isinstance(value, (array.array, tuple)):
        return list(value)
    if hasattr(value, 'tolist') and not isinstance(value, (str, bytes)):
        return value.tolist()
    return value


def config_from_values(values: dict[str, Any], specs: list[ParamSpec]) -> HotflocConfig:
    """Build and validate the whole tree from {ros name: value}; raises ConfigError."""
    by_name = spec_by_name(specs)
    data: dict[str, Any] = {}
    for name, value in values.items():
        spec = by_name.get(name)
        if spec is None:
            continue
        node = data
        parts = spec.dotted.split('.')
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = plain_value(value)
    return from_dict(HotflocConfig, data)


def apply_changes(cfg: HotflocConfig, changes: dict[str, Any],
                  specs: list[ParamSpec]) -> tuple[HotflocConfig, list[str]]:
    """Validated copy of ``cfg`` with {ros name: value} applied; returns (cfg, dotted paths).

    Raises ConfigError naming the parameter when a value is invalid or the parameter is
    read-only. Names that are not config parameters (e.g. ``use_sim_time``) are ignored.
    """
    by_name = spec_by_name(specs)
    changed = []
    for name, value in changes.items():
        spec = by_name.get(name)
        if spec is None:
            continue
        if spec.read_only:
            raise ConfigError(f'{name}: read-only while the node runs; restart the node')
        try:
            cfg = set_dotted(cfg, spec.dotted, plain_value(value))
        except ConfigError as exc:
            raise ConfigError(f'{name}: {exc}') from exc
        changed.append(spec.dotted)
    return cfg, changed


def config_as_yaml_params(cfg: HotflocConfig, node_name: str = 'localiser') -> dict:
    """A ROS 2 parameters-file dict (``{node: {ros__parameters: {...}}}``) for ``cfg``."""
    data = to_dict(cfg)
    node_section = data.pop(NODE_SECTION)
    data.update(node_section)
    return {node_name: {'ros__parameters': data}}


def declare_parameters(node: Any, specs: list[ParamSpec]) -> dict[str, Any]:
    """Declare every spec on the rclpy ``node``; returns {name: value after overrides}."""
    from rcl_interfaces.msg import ParameterDescriptor

    for s in specs:
        desc = ParameterDescriptor(name=s.name, description=s.description,
                                   read_only=s.read_only, dynamic_typing=True)
        node.declare_parameter(s.name, s.default, desc)
    return {s.name: plain_value(node.get_parameter(s.name).value) for s in specs}


def config_leaf_names() -> list[str]:
    """Dotted paths of every config leaf (for documentation and tests)."""
    return list(flatten(HotflocConfig()))


__all__ = [
    'ParamSpec', 'apply_changes', 'config_as_yaml_params', 'config_from_values',
    'config_leaf_names', 'declare_parameters', 'is_read_only', 'needs_localiser_rebuild',
    'parameter_specs', 'plain_value', 'ros_name', 'spec_by_name',
]


# Sections written to config/localiser.yaml (the rest keep their defaults; model.* comes with
# the weights).
LOCALISER_YAML_SECTIONS = ('node.', 'reranker', 'aerial_reranker', 'retrieval.', 'accept.',
                           'refine.', 'preprocess.', 'runtime.')


def localiser_yaml_text(cfg: HotflocConfig | None = None) -> str:
    """Text of config/localiser.yaml: commented ros__parameters for every node-facing leaf."""
    import yaml

    specs = [s for s in parameter_specs(cfg) if _matches(s.dotted, LOCALISER_YAML_SECTIONS)]
    lines = ['# ROS 2 parameters of `ros2 run hotfloc_ros localiser` (generated by',
             '# hotfloc_ros.params.localiser_yaml_text; every other config key is also a',
             '# parameter under its dotted name, see `localiser --list-parameters`).',
             '# Use: localiser --ros-args --params-file config/localiser.yaml',
             '/**:', '  ros__parameters:', '    use_sim_time: false']
    for s in specs:
        text = yaml.safe_dump({s.name: s.default}, default_flow_style=True).strip()[1:-1]
        flag = '; read-only at run time' if s.read_only else ''
        lines.append(f'    {text}  # {s.description}{flag}')
    return '\n'.join(lines) + '\n'
