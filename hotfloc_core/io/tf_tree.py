"""A tf2-like transform tree read from a bag's TF topics (/tf and /tf_static).

Every frame has at most one parent (REP 105 tree). Dynamic edges are sampled transforms
interpolated in time (linear translation, slerp rotation; ``PoseInterpolator``); static edges
hold one transform for all times. ``lookup(target, source, stamp_ns)`` composes the chain
through the nearest common ancestor, as tf2's lookupTransform does, and returns
``T_target_source`` (4x4 float64: source-frame points -> target frame) or None when a dynamic
edge on the chain has no sample bracket within ``max_gap_s`` at that stamp.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from hotfloc_core.errors import InputError
from hotfloc_core.geometry import PoseInterpolator, invert

log = logging.getLogger(__name__)


def frame_name(frame: str) -> str:
    """tf2 frame ids carry no leading slash (``/map`` and ``map`` are the same frame)."""
    return str(frame).lstrip('/')


@dataclass
class _Edge:
    parent: str
    static: bool
    stamps: list[int] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)
    interp: object | None = None


class TfTree:
    """Transform tree; ``add`` samples, then ``lookup``. Frames are compared without '/'."""

    def __init__(self, max_gap_s: float = 2.0) -> None:
        self.max_gap_s = float(max_gap_s)
        self._edges: dict[str, _Edge] = {}

    def __contains__(self, frame: str) -> bool:
        frame = frame_name(frame)
        return frame in self._edges or any(e.parent == frame for e in self._edges.values())

    @property
    def frames(self) -> list[str]:
        return sorted({*self._edges, *(e.parent for e in self._edges.values())})

    def add(self, parent: str, child: str, stamp_ns: int, T_parent_child: np.ndarray,
            static: bool = False) -> None:
        """One sample of edge parent -> child. A child re-parented later keeps its first
        parent (tf2 would warn too); a static sample replaces the previous static value."""
        parent, child = frame_name(parent), frame_name(child)
        if parent == child:
            raise InputError(f'TF: frame {child!r} is its own parent')
        edge = self._edges.get(child)
        if edge is None:
            edge = self._edges[child] = _Edge(parent, static)
        elif edge.parent != parent:
            log.warning('TF: %s already has parent %s; ignoring a transform from %s', child,
                        edge.parent, parent)
            return
        if static or edge.static:
            edge.static = True
            edge.stamps, edge.poses = [0], [np.asarray(T_parent_child, dtype=np.float64)]
        else:
            edge.stamps.append(int(stamp_ns))
            edge.poses.append(np.asarray(T_parent_child, dtype=np.float64))
        edge.interp = None

    def ancestors(self, frame: str) -> list[str]:
        """[frame, parent, grandparent, ..., root]."""
        chain = [frame_name(frame)]
        while chain[-1] in self._edges:
            chain.append(self._edges[chain[-1]].parent)
            if len(chain) > len(self._edges) + 1:
                raise InputError(f'TF: cycle through {chain[-1]!r}')
        return chain

    def root(self, frame: str) -> str:
        return self.ancestors(frame)[-1]

    def sample_stamps(self, frame: str) -> np.ndarray:
        """Stamps (M,) int64 of the first dynamic edge from ``frame`` towards the root (the
        times at which its pose is observed); empty when the whole chain is static."""
        for f in self.ancestors(frame)[:-1]:
            edge = self._edges[f]
            if not edge.static:
                return np.unique(np.asarray(edge.stamps, dtype=np.int64))
        return np.zeros(0, dtype=np.int64)

    def _edge_at(self, child: str, stamp_ns: int) -> np.ndarray | None:

        edge = self._edges[child]
        if edge.static:
            return edge.poses[0]
        if edge.interp is None:
            edge.interp = PoseInterpolator(np.asarray(edge.stamps, dtype=np.int64),
                                           np.stack(edge.poses), self.max_gap_s)
        return edge.interp.at(stamp_ns)

    def _to_ancestor(self, chain: list[str], stamp_ns: int) -> np.ndarray | None:
        """T_chain[-1]_chain[0]: product of the edges along ``chain`` (child first)."""
        T = np.eye(4)
        for child in chain[:-1]:
            step = self._edge_at(child, stamp_ns)
            if step is None:
                return None
            T = step @ T
        return T

    def lookup(self, target: str, source: str, stamp_ns: int) -> np.ndarray | None:
        """T_target_source (4, 4) float64 at ``stamp_ns``; InputError if the frames are not
        connected, None if a dynamic edge has no sample bracket at that time."""
        up_s, up_t = self.ancestors(source), self.ancestors(target)
        common = next((f for f in up_s if f in up_t), None)
        if common is None:
            raise InputError(f'TF: frames {frame_name(target)!r} and {frame_name(source)!r} '
                             f'are not connected (roots {up_t[-1]!r} and {up_s[-1]!r})')
        T_c_s = self._to_ancestor(up_s[:up_s.index(common) + 1], stamp_ns)
        T_c_t = self._to_ancestor(up_t[:up_t.index(common) + 1], stamp_ns)
        if T_c_s is None or T_c_t is None:
            return None
        return invert(T_c_t) @ T_c_s
