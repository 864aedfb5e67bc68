"""rosbag2 readers (sqlite3 and mcap; bag directories or single storage files), no ROS needed.

Uses ``rosbags.highlevel.AnyReader`` with the bag's embedded message definitions (falling back to
the ROS 2 Jazzy typestore). A bare ``.mcap`` / ``.db3`` file (or a bag directory that lost its
metadata.yaml) is read through a temporary directory holding a link to it and a generated
metadata.yaml. Stamps are ``header.stamp`` in ns (the record time when the header stamp is 0).
"""

from __future__ import annotations

import contextlib
import logging
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hotfloc_core.errors import InputError
from hotfloc_core.geometry import make_transform, quat_to_matrix
from hotfloc_core.io.pointcloud2 import decode_pointcloud2

if TYPE_CHECKING:
    from hotfloc_core.io.tf_tree import TfTree

log = logging.getLogger(__name__)

CLOUD_TYPE = 'sensor_msgs/msg/PointCloud2'
POSE_TYPES = ('geometry_msgs/msg/PoseStamped', 'geometry_msgs/msg/PoseWithCovarianceStamped',
              'nav_msgs/msg/Odometry', 'tf2_msgs/msg/TFMessage')
PREFERRED_POSE_TOPICS = ('/gt_pose', '/ground_truth', '/pose')
STORAGE_SUFFIXES = {'.mcap': 'mcap', '.db3': 'sqlite3'}


def normalise_type(msgtype: str) -> str:
    """'pkg/Type' or 'pkg/msg/Type' -> 'pkg/msg/Type'."""
    parts = msgtype.split('/')
    return f'{parts[0]}/msg/{parts[1]}' if len(parts) == 2 else msgtype


def is_bag(path: str | Path) -> bool:
    p = Path(path)
    if p.is_file():
        return p.suffix in STORAGE_SUFFIXES
    return p.is_dir() and ((p / 'metadata.yaml').is_file() or bool(_storage_files(p)))


def _storage_files(directory: Path) -> list[Path]:
    return sorted(f for f in directory.iterdir() if f.suffix in STORAGE_SUFFIXES)


@contextlib.contextmanager
def open_bag(path: str | Path) -> Iterator[Any]:
    """Open a rosbag2 directory or single .mcap/.db3 file; yields an opened AnyReader."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    p = Path(path)
    if not p.exists():
        raise InputError(f'{p}: no such bag file or directory')
    with contextlib.ExitStack() as stack:
        bag_dir = p
        if p.is_file() or not (p / 'metadata.yaml').is_file():
            bag_dir = stack.enter_context(_synthesised_bag_dir(p))
        try:
            reader = stack.enter_context(
                AnyReader([bag_dir], default_typestore=get_typestore(Stores.ROS2_JAZZY)))
        except (AnyReaderError, Exception) as exc:
            raise InputError(f'{p}: cannot read rosbag2: {exc}') from exc
        yield reader


@contextlib.contextmanager
def _synthesised_bag_dir(path: Path) -> Iterator[Path]:
    """A temporary bag directory: a link to the storage file plus a generated metadata.yaml."""
    import yaml
    from rosbags.rosbag2.storage_mcap import McapReader
    from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader

    files = [path] if path.is_file() else _storage_files(path)
    if len(files) != 1 or files[0].suffix not in STORAGE_SUFFIXES:
        raise InputError(f'{path}: not a rosbag2 (no metadata.yaml and not exactly one '
                         f'.mcap/.db3 file)')
    storage_file = files[0].resolve()
    storage_id = STORAGE_SUFFIXES[storage_file.suffix]
    plugin = McapReader if storage_id == 'mcap' else Sqlite3Reader
    try:
        storage = plugin(storage_file)
        storage.open()
        conns = list(storage.connections)
        storage.close()
    except Exception as exc:
        raise InputError(f'{storage_file}: cannot read {storage_id} storage: {exc}') from exc
    counts: dict[tuple[str, str], int] = {}
    for c in conns:
        key = (c.topic, normalise_type(c.msgtype))
        counts[key] = counts.get(key, 0) + int(c.msgcount or 0)
    meta = {'rosbag2_bagfile_information': {
        'version': 9, 'storage_identifier': storage_id,
        'relative_file_paths': [storage_file.name],
        'duration': {'nanoseconds': 0}, 'starting_time': {'nanoseconds_since_epoch': 0},
        'message_count': sum(counts.values()), 'compression_format': '', 'compression_mode': '',
        'topics_with_message_count': [
            {'message_count': n, 'topic_metadata': {
                'name': topic, 'type': msgtype, 'serialization_format': 'cdr',
                'offered_qos_profiles': []}}
            for (topic, msgtype), n in counts.items()],
    }}
    with tempfile.TemporaryDirectory(prefix='hotfloc-bag-') as tmp:
        tmp_dir = Path(tmp)
        (tmp_dir / storage_file.name).symlink_to(storage_file)
        (tmp_dir / 'metadata.yaml').write_text(yaml.safe_dump(meta))
        yield tmp_dir


def list_topics(path: str | Path) -> dict[str, str]:
    """{topic: 'pkg/msg/Type'} of a bag."""
    with open_bag(path) as reader:
        return {c.topic: normalise_type(c.msgtype) for c in reader.connections}


def _topic_error(path: Path, what: str, asked: str | None, found: list[str], flag: str) -> str:
    head = f'{what} topic {asked!r} not found in {path}' if asked else \
        f'{path}: cannot choose the {what} topic'
    listing = ', '.join(found) if found else 'none'
    return f'{head}; {what} topics found: {listing}; pass {flag} TOPIC'


def resolve_cloud_topic(path: str | Path, topic: str | None,
                        topics: dict[str, str] | None = None) -> str:
    """The PointCloud2 topic to read: ``topic`` if present, else the only one in the bag."""
    topics = list_topics(path) if topics is None else topics
    found = sorted(t for t, ty in topics.items() if ty == CLOUD_TYPE)
    if topic is not None and topics.get(topic) == CLOUD_TYPE:
        return topic
    if topic is None and len(found) == 1:
        return found[0]
    raise InputError(_topic_error(Path(path), 'PointCloud2', topic, found, '--cloud-topic'))


def resolve_pose_topic(path: str | Path, topic: str | None,
                       topics: dict[str, str] | None = None) -> str:
    """The pose topic: ``topic`` (``/tf:child`` selects a TF child frame), else the only pose
    topic, else the first of /gt_pose, /ground_truth, /pose present."""
    topics = list_topics(path) if topics is None else topics
    found = sorted(t for t, ty in topics.items() if ty in POSE_TYPES)
    if topic is not None:
        if topics.get(topic.split(':', 1)[0]) in POSE_TYPES:
            return topic
    elif len(found) == 1:
        return found[0]
    else:
        for preferred in PREFERRED_POSE_TOPICS:
            if preferred in found:
                log.info('using pose topic %s (of %s); pass --pose-topic to choose', preferred,
                         ', '.join(found))
                return preferred
    listing = [f'{t} ({topics[t].rsplit("/", 1)[-1]})' for t in found]
    raise InputError(_topic_error(Path(path), 'pose', topic, listing, '--pose-topic'))


def stamp_ns(header: Any, fallback_ns: int) -> int:
    ns = int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
    return ns if ns > 0 else int(fallback_ns)


def iter_cloud_messages(path: str | Path, topic: str | None = None,
                        on_error: Callable[[int, InputError], None] | None = None
                        ) -> Iterator[tuple[int, np.ndarray, str]]:
    """Yield ``(stamp_ns, points (N, 3) float32, frame_id)`` of a PointCloud2 topic, bag order.

    A message that cannot be deserialised or decoded raises InputError, or, when ``on_error``
    is given, is reported as ``on_error(record_time_ns, error)`` and skipped.
    """
    with open_bag(path) as reader:
        topics = {c.topic: normalise_type(c.msgtype) for c in reader.connections}
        topic = resolve_cloud_topic(path, topic, topics)
        conns = [c for c in reader.connections if c.topic == topic]
        for conn, t_ns, raw in reader.messages(connections=conns):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
                item = (stamp_ns(msg.header, t_ns), decode_pointcloud2(msg),
                        str(msg.header.frame_id))
            except Exception as exc:  # corrupt CDR surfaces as struct/index/value errors
                err = exc if isinstance(exc, InputError) else InputError(
                    f'{path}: {topic} message at {t_ns} ns is corrupt: {exc}')
                if on_error is None:
                    raise err from exc
                on_error(int(t_ns), err)
                continue
            yield item


def count_messages(path: str | Path, topic: str) -> int:
    with open_bag(path) as reader:
        return sum(int(c.msgcount or 0) for c in reader.connections if c.topic == topic)


def read_clouds(path: str | Path, topic: str | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(stamp_ns, points (N, 3) float32 body frame)`` of a PointCloud2 topic."""
    for stamp, points, _ in iter_cloud_messages(path, topic):
        yield stamp, points


def _pose_to_matrix(pose: Any) -> np.ndarray:
    q = pose.orientation
    p = pose.position
    return make_transform(quat_to_matrix([q.x, q.y, q.z, q.w]), [p.x, p.y, p.z])


def _transform_to_matrix(tf: Any) -> np.ndarray:
    q, t = tf.rotation, tf.translation
    return make_transform(quat_to_matrix([q.x, q.y, q.z, q.w]), [t.x, t.y, t.z])


TF_TYPE = 'tf2_msgs/msg/TFMessage'


def read_tf_tree(path: str | Path, max_gap_s: float = 2.0) -> TfTree:
    """Every transform of every TF topic of the bag (``/tf``, ``/tf_static``, ...) as a tree;
    topics whose name contains ``static`` hold static transforms."""
    from hotfloc_core.io.tf_tree import TfTree

    tree = TfTree(max_gap_s)
    with open_bag(path) as reader:
        conns = [c for c in reader.connections if normalise_type(c.msgtype) == TF_TYPE]
        for conn, t_ns, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            for tf in msg.transforms:
                tree.add(str(tf.header.frame_id), str(tf.child_frame_id),
                         stamp_ns(tf.header, t_ns), _transform_to_matrix(tf.transform),
                         static='static' in conn.topic)
    return tree


def parse_tf_pose_topic(topic: str) -> tuple[str, str | None, str | None]:
    """``/tf:CHILD`` or ``/tf:TARGET>CHILD`` -> (topic, target or None, child or None)."""
    name, _, frames = topic.partition(':')
    target, sep, child = frames.rpartition('>')
    return name, (target or None) if sep else None, child or None


def read_tf_poses(path: str | Path, topic: str, max_gap_s: float = 2.0
                  ) -> tuple[np.ndarray, np.ndarray, TfTree, str, str]:
    """Poses of a TF frame composed through the whole tree (e.g. map -> odom -> base_link).

    ``topic`` is ``/tf:CHILD`` (target = the root of CHILD's tree) or ``/tf:TARGET>CHILD``.
    Returns stamps (M,) int64 ns (those of the first dynamic edge above CHILD), T_target_child
    (M, 4, 4) float64, the tree, the target frame and the child frame.
    """
    name, target, child = parse_tf_pose_topic(topic)
    if not child:
        raise InputError(f'{name} is a TF topic: give the body frame as --pose-topic '
                         f'{name}:CHILD_FRAME (or {name}:MAP_FRAME>CHILD_FRAME)')
    tree = read_tf_tree(path, max_gap_s)
    for frame in (child, target):
        if frame is not None and frame not in tree:
            raise InputError(f'{path}: TF frame {frame!r} not found; frames: '
                             f'{", ".join(tree.frames) or "none"}')
    target = target or tree.root(child)
    stamps = tree.sample_stamps(child)
    if stamps.size == 0:
        raise InputError(f'{path}: TF chain {target} -> {child} is static (no motion)')
    mats = [tree.lookup(target, child, int(t)) for t in stamps]
    keep = [i for i, T in enumerate(mats) if T is not None]
    if not keep:
        raise InputError(f'{path}: no time at which the TF chain {target} -> {child} is known')
    return stamps[keep], np.stack([mats[i] for i in keep]), tree, target, child


def read_poses(path: str | Path, topic: str | None = None, child_frame: str | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Poses of a topic as ``(stamps (M,) int64 ns sorted, T_map_body (M, 4, 4) float64)``.

    PoseStamped, PoseWithCovarianceStamped, Odometry, or TFMessage: ``/tf:CHILD`` (or
    ``child_frame``) composes the transforms of all TF topics from the root of CHILD's tree
    down to CHILD (``/tf:MAP>CHILD`` names the target frame; ``read_tf_poses``). Messages are
    sorted by stamp (out-of-order input is fine) and duplicate stamps keep the first message.
    """
    topics = list_topics(path)
    topic = resolve_pose_topic(path, topic, topics)
    name = topic.partition(':')[0]
    if topics[name] == TF_TYPE:
        st, poses = read_tf_poses(path, f'{name}:{child_frame}' if child_frame else topic)[:2]
        return st, poses
    stamps: list[int] = []
    mats: list[np.ndarray] = []
    with open_bag(path) as reader:
        conns = [c for c in reader.connections if c.topic == name]
        for conn, t_ns, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            for stamp, T in _poses_of(msg, topics[name], t_ns):
                stamps.append(stamp)
                mats.append(T)
    if not stamps:
        raise InputError(f'{path}: no poses on {topic}')
    order = np.argsort(np.asarray(stamps, dtype=np.int64), kind='stable')
    st = np.asarray(stamps, dtype=np.int64)[order]
    poses = np.stack(mats)[order]
    keep = np.concatenate([[True], np.diff(st) > 0])
    return st[keep], poses[keep]


def _poses_of(msg: Any, msgtype: str, t_ns: int) -> Iterator[tuple[int, np.ndarray]]:
    if msgtype == 'geometry_msgs/msg/PoseStamped':
        yield stamp_ns(msg.header, t_ns), _pose_to_matrix(msg.pose)
    elif msgtype in ('geometry_msgs/msg/PoseWithCovarianceStamped', 'nav_msgs/msg/Odometry'):
        yield stamp_ns(msg.header, t_ns), _pose_to_matrix(msg.pose.pose)


