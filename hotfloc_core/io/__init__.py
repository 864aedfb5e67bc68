"""Input readers: PointCloud2 decoding, rosbag2 bags, folder datasets.

``open_source(path, ...)`` detects a bag (directory or .mcap/.db3 file) or a folder dataset and
iterates ``(Submap, T_map_body)`` pairs; build-map and evaluate both read through it.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hotfloc_core.errors import InputError

if TYPE_CHECKING:
    from hotfloc_core.types import Submap

log = logging.getLogger(__name__)


class SubmapSource:
    """Iterable of ``(Submap, T_map_body (4, 4) float64)`` from a bag or a folder dataset.

    ``len()`` is the number of clouds in the source; clouds without a pose (outside the pose
    span or across a gap > max_gap_s) are skipped and counted in ``skipped_no_pose``.
    """

    def __init__(self, path: str | Path, cloud_topic: str | None = None,
                 pose_topic: str | None = None, max_gap_s: float = 1.0) -> None:
        from hotfloc_core.io import bags, folders

        self.path = Path(path)
        self.skipped_no_pose = 0
        if folders.is_folder_dataset(self.path):
            self.kind = 'folder'
            self._rows = folders.read_poses_csv(self.path)
            self.cloud_topic = self.pose_topic = None
            self._count = len(self._rows)
        elif bags.is_bag(self.path):
            self.kind = 'bag'
            topics = bags.list_topics(self.path)
            self.cloud_topic = bags.resolve_cloud_topic(self.path, cloud_topic, topics)
            self.pose_topic = bags.resolve_pose_topic(self.path, pose_topic, topics)
            stamps, poses = bags.read_poses(self.path, self.pose_topic)
            self._interp = bags.PoseInterpolator(stamps, poses, max_gap_s)
            self._count = bags.count_messages(self.path, self.cloud_topic)
        elif self.path.exists():
            raise InputError(f'{self.path}: neither a rosbag2 (metadata.yaml, .mcap, .db3) nor '
                             'a folder dataset (submaps/ + poses.csv)')
        else:
            raise InputError(f'{self.path}: no such file or directory')

    def __len__(self) -> int:
        return self._count

    def describe(self) -> str:
        if self.kind == 'folder':
            return f'folder {self.path}'
        return f'bag {self.path} clouds {self.cloud_topic} poses {self.pose_topic}'

    def __iter__(self) -> Iterator[tuple[Submap, np.ndarray]]:
        from hotfloc_core.types import Submap

        self.skipped_no_pose = 0
        if self.kind == 'folder':
            from hotfloc_core.io.folders import load_cloud

            for row in self._rows:
                yield Submap(load_cloud(row.path), row.stamp_ns, 'base_link'), row.T_map_body
            return
        from hotfloc_core.io.bags import iter_cloud_messages

        for stamp, points, frame in iter_cloud_messages(self.path, self.cloud_topic):
            T = self._interp.at(stamp)
            if T is None:
                self.skipped_no_pose += 1
                log.debug('cloud at %d ns has no pose within the max gap; skipped', stamp)
                continue
            yield Submap(points, stamp, frame or 'base_link'), T
        if self.skipped_no_pose:
            log.warning('%s: %d clouds skipped (no pose within the max gap)', self.path,
                        self.skipped_no_pose)


def open_source(path: str | Path, cloud_topic: str | None = None, pose_topic: str | None = None,
                max_gap_s: float = 1.0) -> SubmapSource:
    """Bag or folder dataset at ``path`` as an iterable of ``(Submap, T_map_body)``."""
    return SubmapSource(path, cloud_topic, pose_topic, max_gap_s)
