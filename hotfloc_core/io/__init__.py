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
from hotfloc_core.geometry import PoseInterpolator

if TYPE_CHECKING:
    from hotfloc_core.types import Submap

log = logging.getLogger(__name__)


class SubmapSource:
    """Iterable of ``(Submap, T_map_body (4, 4) float64)`` from a bag or a folder dataset.

    ``len()`` is the number of clouds in the source. Clouds without a pose (outside the pose
    span or across a gap > max_gap_s) are skipped and counted in ``skipped_no_pose``; with
    ``skip_bad`` (default) an unreadable cloud (corrupt message or file, missing x/y/z, ...)
    is logged, skipped and counted in ``skipped_bad``, otherwise its InputError propagates.
    """

    def __init__(self, path: str | Path, cloud_topic: str | None = None,
                 pose_topic: str | None = None, max_gap_s: float = 1.0,
                 skip_bad: bool = True) -> None:
        from hotfloc_core.io import bags, folders, wild_places

        self.path = Path(path)
        self.layout = None       # wild_places.Layout for a (CS-)Wild-Places source
        self.skip_bad = skip_bad
        self.skipped_no_pose = 0
        self.skipped_bad = 0
        self._tf = None          # TfTree when poses come from TF (clouds may be in a sensor frame)
        self._tf_child = ''
        self._extrinsic_warned: set[str] = set()
        if wild_places.is_wild_places(self.path):
            self.kind = 'folder'
            self.layout = wild_places.open_layout(self.path)
            self._rows = wild_places.folder_rows(self.layout)
            self.cloud_topic = self.pose_topic = None
            self._count = len(self._rows)
            log.info('source: %s', self.layout.describe())
        elif folders.is_folder_dataset(self.path):
            self.kind = 'folder'
            self._rows = folders.read_poses_csv(self.path)
            self.cloud_topic = self.pose_topic = None
            self._count = len(self._rows)
        elif bags.is_bag(self.path):
            self.kind = 'bag'
            topics = bags.list_topics(self.path)
            self.cloud_topic = bags.resolve_cloud_topic(self.path, cloud_topic, topics)
            self.pose_topic = bags.resolve_pose_topic(self.path, pose_topic, topics)
            if topics[self.pose_topic.partition(':')[0]] == bags.TF_TYPE:
                stamps, poses, self._tf, _, self._tf_child = bags.read_tf_poses(
                    self.path, self.pose_topic, max_gap_s)
            else:
                stamps, poses = bags.read_poses(self.path, self.pose_topic)
            self._interp = PoseInterpolator(stamps, poses, max_gap_s)
            self._count = bags.count_messages(self.path, self.cloud_topic)
        elif self.path.exists():
            raise InputError(f'{self.path}: neither a rosbag2 (metadata.yaml, .mcap, .db3) nor '
                             'a folder dataset (submaps/ + poses.csv) nor a (CS-)Wild-Places '
                             'sequence (Clouds/ or clouds/ + poses CSV)')
        else:
            raise InputError(f'{self.path}: no such file or directory')

    def __len__(self) -> int:
        return self._count

    def describe(self) -> str:
        if self.layout is not None:
            return self.layout.describe()
        if self.kind == 'folder':
            return f'folder {self.path}'
        return f'bag {self.path} clouds {self.cloud_topic} poses {self.pose_topic}'

    def _bad(self, where: int | str, exc: InputError) -> None:
        if not self.skip_bad:
            raise exc
        self.skipped_bad += 1
        log.warning('skipping unreadable cloud (%s): %s', where, exc)

    def __iter__(self) -> Iterator[tuple[Submap, np.ndarray]]:
        self.skipped_no_pose = self.skipped_bad = 0
        yield from self._iter_folder() if self.kind == 'folder' else self._iter_bag()
        if self.skipped_no_pose or self.skipped_bad:
            log.warning('%s: %d clouds skipped without a pose within the max gap, %d '
                        'unreadable', self.path, self.skipped_no_pose, self.skipped_bad)

    def _iter_folder(self) -> Iterator[tuple[Submap, np.ndarray]]:
        from hotfloc_core.io.folders import load_cloud
        from hotfloc_core.types import Submap

        for row in self._rows:
            try:
                points = load_cloud(row.path)
            except InputError as exc:
                self._bad(row.path.name, exc)
                continue
            yield Submap(points, row.stamp_ns, 'base_link'), row.T_map_body

    def _iter_bag(self) -> Iterator[tuple[Submap, np.ndarray]]:
        from hotfloc_core.io.bags import iter_cloud_messages
        from hotfloc_core.types import Submap

        for stamp, points, frame in iter_cloud_messages(self.path, self.cloud_topic,
                                                        on_error=self._bad):
            T = self._interp.at(stamp)
            if T is not None and self._tf is not None and frame:
                T = self._to_cloud_frame(T, frame, stamp)
            if T is None:
                self.skipped_no_pose += 1
                log.debug('cloud at %d ns has no pose within the max gap; skipped', stamp)
                continue
            yield Submap(points, stamp, frame or 'base_link'), T


    def _to_cloud_frame(self, T_map_child: np.ndarray, frame: str, stamp: int
                        ) -> np.ndarray | None:
        """T_map_cloud = T_map_child @ T_child_cloud when the cloud's frame is another TF frame
        (e.g. a LiDAR under base_link via /tf_static); unchanged if the tree lacks it, None
        if the chain is not known at ``stamp``."""
        connected, T_child_cloud = frame in self._tf, None
        if connected:
            try:
                T_child_cloud = self._tf.lookup(self._tf_child, frame, stamp)
            except InputError as exc:                 # in the tree, under another root
                connected = False
                log.debug('%s', exc)
        if not connected:
            if frame not in self._extrinsic_warned:
                self._extrinsic_warned.add(frame)
                log.warning('cloud frame %r is not connected to %r in TF: using the %r pose '
                            'as the cloud pose', frame, self._tf_child, self._tf_child)
            return T_map_child
        return None if T_child_cloud is None else T_map_child @ T_child_cloud


def open_source(path: str | Path, cloud_topic: str | None = None, pose_topic: str | None = None,
                max_gap_s: float = 1.0, skip_bad: bool = True) -> SubmapSource:
    """Bag or folder dataset at ``path`` as an iterable of ``(Submap, T_map_body)``."""
    return SubmapSource(path, cloud_topic, pose_topic, max_gap_s, skip_bad)
