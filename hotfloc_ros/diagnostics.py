"""DiagnosticArray messages of the localiser node (one status per processed submap + heartbeat).

Levels: OK = pose accepted and published; WARN = submap processed but no candidate passed the
gates (``reason`` says which gate); ERROR = the submap could not be processed (bad cloud, no map,
internal fault; ``reason`` says why). The node keeps running in every case.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from hotfloc_core.types import LocalisationResult
from hotfloc_ros.conversions import ns_to_stamp

STATUS_NAME = 'hotfloc_localiser: localisation'
HEARTBEAT_NAME = 'hotfloc_localiser: node'
OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR


@dataclass
class NodeCounters:
    """Running totals since start (all submaps, never reset)."""

    received: int = 0
    processed: int = 0
    accepted: int = 0
    rejected: int = 0
    errors: int = 0
    dropped_stale: int = 0  # overwritten by a newer submap before the worker took it
    dropped_rate_limit: int = 0  # skipped because of publish_rate_limit
    dropped_scans: int = 0  # scans mode: scan queue overflow or no odometry for the scan
    held_odometry: int = 0  # accepted fixes the odometry gate held back (odometry_jump)
    duplicates: int = 0  # reliability auto: copies of a cloud the second subscription delivered

    def as_pairs(self) -> list[tuple[str, str]]:
        pairs = [(f.name, str(getattr(self, f.name))) for f in fields(self)]
        pairs.append(('dropped', str(self.dropped_stale + self.dropped_rate_limit)))
        return pairs


def _fmt(values) -> str:
    return ','.join('' if v is None else (f'{v:.4f}' if isinstance(v, float) else str(v))
                    for v in values)


def _kv(pairs: list[tuple[str, str]]) -> list[KeyValue]:
    return [KeyValue(key=k, value=v) for k, v in pairs]


def result_status(result: LocalisationResult, counters: NodeCounters, hardware_id: str,
                  extra: list[tuple[str, str]] | None = None) -> DiagnosticStatus:
    """Status of one processed submap: candidates, scores, inliers, per-stage ms, counters."""
    level = OK if result.accepted else WARN
    message = 'pose accepted' if result.accepted else f'rejected: {result.reason or "no match"}'
    pairs = [('stamp_ns', str(result.stamp_ns)), ('accepted', str(bool(result.accepted))),
             ('reason', result.reason or ''),
             # accepted below accept.min_inliers because the odometry prediction confirmed it
             ('odometry_confirmed', 'true' if result.odometry_confirmed else 'false')]
    pairs += [(k, str(v)) for k, v in result.work.items()]   # registrations, icp_runs
    pairs += [(f'{stage}_ms', f'{ms:.2f}') for stage, ms in result.timings_ms.items()]
    cands = result.candidates
    pairs += [('candidate_ids', _fmt(c.index for c in cands)),
              ('retrieval_scores', _fmt(float(c.retrieval_score) for c in cands)),
              ('rerank_scores', _fmt(None if c.rerank_score is None else float(c.rerank_score)
                                     for c in cands)),
              ('matched_index', '' if result.matched_index is None
               else str(result.matched_index))]
    reg = result.registration
    if reg is not None:
        pairs += [('inliers', str(reg.inlier_count)), ('inlier_ratio', f'{reg.inlier_ratio:.4f}'),
                  ('correspondences', str(reg.correspondences)),
                  ('fitness', f'{reg.fitness:.4f}'),
                  ('refined', 'true' if reg.refined else 'false')]
    pairs += counters.as_pairs() + (extra or [])
    return DiagnosticStatus(level=level, name=STATUS_NAME, message=message,
                            hardware_id=hardware_id, values=_kv(pairs))


def error_status(reason: str, stamp_ns: int, counters: NodeCounters, hardware_id: str,
                 extra: list[tuple[str, str]] | None = None) -> DiagnosticStatus:
    """ERROR status for a submap that could not be processed."""
    pairs = [('stamp_ns', str(stamp_ns)), ('accepted', 'False'), ('reason', reason)]
    pairs += counters.as_pairs() + (extra or [])
    return DiagnosticStatus(level=ERROR, name=STATUS_NAME, message=f'error: {reason}',
                            hardware_id=hardware_id, values=_kv(pairs))


def heartbeat_status(level: bytes, message: str, counters: NodeCounters, hardware_id: str,
                     extra: list[tuple[str, str]] | None = None) -> DiagnosticStatus:
    """Periodic node status (map loaded?, counters), published even when no cloud arrives."""
    return DiagnosticStatus(level=level, name=HEARTBEAT_NAME, message=message,
                            hardware_id=hardware_id,
                            values=_kv(counters.as_pairs() + (extra or [])))


def diagnostic_array(statuses: list[DiagnosticStatus], stamp_ns: int) -> DiagnosticArray:
    msg = DiagnosticArray()
    msg.header.stamp = ns_to_stamp(max(0, int(stamp_ns)))
    msg.status = statuses
    return msg


def status_values(status: DiagnosticStatus) -> dict[str, str]:
    """{key: value} of a DiagnosticStatus (for tests and tools)."""
    return {kv.key: kv.value for kv in status.values}


@dataclass
class StatusReading:
    """What a listener (replay, benches) takes from one of the node's DiagnosticStatus.

    heartbeat: the node status (``HEARTBEAT_NAME``); ok: its level is OK; error: its ERROR
    message (None while the map is still loading); stamp_ns: the submap stamp of a per-submap
    status (None otherwise); level: int level; values: the key/value pairs.
    """

    heartbeat: bool
    ok: bool
    error: str | None
    stamp_ns: int | None
    level: int
    values: dict[str, str]


def read_status(status: DiagnosticStatus) -> StatusReading:
    values = status_values(status)
    level = int.from_bytes(status.level, 'little') if isinstance(status.level, bytes) \
        else int(status.level)
    heartbeat = status.name.endswith('node')
    error = status.message if (heartbeat and status.level == ERROR
                               and 'loading' not in status.message) else None
    stamp = int(values['stamp_ns']) if not heartbeat and values.get('stamp_ns') else None
    return StatusReading(heartbeat, heartbeat and status.level == OK, error, stamp, level,
                         values)
