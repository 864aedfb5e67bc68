"""MarkerArray for RViz: candidate positions coloured by score, the accepted match and the pose.

Namespaces: ``candidates`` (one sphere per candidate, red = lowest score, green = highest,
id = rank), ``candidate_labels`` (text "map id: score" above each sphere), ``match`` (a line
from the query pose to the matched candidate) and ``pose`` (an arrow at the accepted pose).
Every publication first deletes the previous markers (DELETEALL).
"""

from __future__ import annotations

from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from hotfloc_core.types import LocalisationResult
from hotfloc_ros.conversions import clean_frame_id, matrix_to_pose, ns_to_stamp


def score_colour(score: float, lo: float, hi: float) -> ColorRGBA:
    """Red (lo) -> green (hi); equal scores are green."""
    t = 1.0 if hi - lo < 1e-12 else min(1.0, max(0.0, (score - lo) / (hi - lo)))
    return ColorRGBA(r=float(1.0 - t), g=float(t), b=0.1, a=0.9)


def _marker(ns: str, mid: int, mtype: int, frame: str, stamp_ns: int) -> Marker:
    m = Marker()
    m.header.frame_id = frame
    m.header.stamp = ns_to_stamp(stamp_ns)
    m.ns, m.id, m.type, m.action = ns, mid, mtype, Marker.ADD
    m.pose.orientation.w = 1.0
    return m


def result_markers(result: LocalisationResult, map_frame: str) -> MarkerArray:
    """Markers of one localisation result (in ``map_frame``, stamped with the submap stamp)."""
    frame = clean_frame_id(map_frame)
    clear = Marker()
    clear.header.frame_id = frame
    clear.action = Marker.DELETEALL
    markers = [clear]
    cands = result.candidates
    scores = [c.rerank_score if c.rerank_score is not None else c.retrieval_score for c in cands]
    lo, hi = (min(scores), max(scores)) if scores else (0.0, 1.0)
    for rank, (cand, score) in enumerate(zip(cands, scores)):
        m = _marker('candidates', rank, Marker.SPHERE, frame, result.stamp_ns)
        m.pose = matrix_to_pose(cand.T_map_cand)
        m.scale.x = m.scale.y = m.scale.z = 2.0 if cand.index == result.matched_index else 1.0
        m.color = score_colour(float(score), float(lo), float(hi))
        markers.append(m)
        label = _marker('candidate_labels', rank, Marker.TEXT_VIEW_FACING, frame,
                        result.stamp_ns)
        label.pose.position.x = m.pose.position.x
        label.pose.position.y = m.pose.position.y
        label.pose.position.z = m.pose.position.z + 2.0
        label.scale.z = 1.0
        label.color = ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)
        label.text = f'{cand.index}: {float(score):.3f}'
        markers.append(label)
    if result.accepted and result.T_map_query is not None:
        arrow = _marker('pose', 0, Marker.ARROW, frame, result.stamp_ns)
        arrow.pose = matrix_to_pose(result.T_map_query)
        arrow.scale.x, arrow.scale.y, arrow.scale.z = 3.0, 0.5, 0.5
        arrow.color = ColorRGBA(r=0.1, g=0.4, b=1.0, a=1.0)
        markers.append(arrow)
        matched = [c for c in cands if c.index == result.matched_index]
        if matched:
            line = _marker('match', 0, Marker.LINE_LIST, frame, result.stamp_ns)
            line.scale.x = 0.3
            line.color = ColorRGBA(r=1.0, g=1.0, b=0.0, a=1.0)
            a, b = result.T_map_query[:3, 3], matched[0].T_map_cand[:3, 3]
            line.points = [Point(x=float(a[0]), y=float(a[1]), z=float(a[2])),
                           Point(x=float(b[0]), y=float(b[1]), z=float(b[2]))]
            markers.append(line)
    return MarkerArray(markers=markers)
