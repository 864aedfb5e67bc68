"""Issue 11, build faults: kill -9 mid-build, disk full, failed swap; the old map survives."""

import errno
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from map_fakes import FINGERPRINT, LEVEL_DIMS, fake_encode, random_cloud

from hotfloc_core import database_format, database_writer
from hotfloc_core.database import MapDatabase
from hotfloc_core.database_format import NPY_HEADER_BYTES
from hotfloc_core.errors import MapDatabaseError
from hotfloc_core.geometry import make_transform
from hotfloc_core.io.folders import write_folder_dataset
from hotfloc_core.mapping import build_map
from hotfloc_core.preprocess import Preprocessor

TEST_DIR = Path(__file__).resolve().parent
REPO = TEST_DIR.parent


def _dataset(root, n, seed):
    rng = np.random.default_rng(seed)
    clouds = [random_cloud(rng, 300) for _ in range(n)]
    poses = [make_transform(np.eye(3), [3.0 * i, 0, 0]) for i in range(n)]
    return write_folder_dataset(root, clouds, poses, list(range(n)))


def _build(src, out, **kw):
    from hotfloc_core.config import HotflocConfig

    return build_map(src, out, fake_encode, FINGERPRINT, LEVEL_DIMS,
                     Preprocessor(voxel_size_m=0.5, min_points=16), HotflocConfig(),
                     progress=False, **kw)


@pytest.fixture()
def old_map(tmp_path):
    _build(_dataset(tmp_path / 'old', 3, 0), tmp_path / 'map')
    db = MapDatabase.open(tmp_path / 'map', verify=True)
    return tmp_path / 'map', np.array(db.global_descriptors)


def _assert_old_intact(path, desc):
    db = MapDatabase.open(path, FINGERPRINT, verify=True)
    np.testing.assert_array_equal(db.global_descriptors, desc)


CHILD = textwrap.dedent("""
    import sys, time
    sys.path[:0] = [{test!r}, {repo!r}]
    import map_fakes
    from hotfloc_core.config import HotflocConfig
    from hotfloc_core.mapping import build_map
    from hotfloc_core.preprocess import Preprocessor

    def slow_encode(clouds):
        time.sleep(0.05)
        return map_fakes.fake_encode(clouds)

    cfg = HotflocConfig()
    cfg.build.batch_size = 1
    build_map({src!r}, {out!r}, slow_encode, map_fakes.FINGERPRINT, map_fakes.LEVEL_DIMS,
              Preprocessor(voxel_size_m=0.5, min_points=16), cfg, overwrite=True,
              progress=False)
""")


def test_kill_9_mid_build_leaves_previous_map(tmp_path, old_map):
    path, desc = old_map
    src = _dataset(tmp_path / 'new', 200, 1)
    code = CHILD.format(test=str(TEST_DIR), repo=str(REPO), src=str(src), out=str(path))
    env = {**os.environ, 'OMP_NUM_THREADS': '1'}
    proc = subprocess.Popen([sys.executable, '-c', code], env=env)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            partial = list(tmp_path.glob('.map.partial-*/global_desc.npy'))
            if partial and partial[0].stat().st_size > NPY_HEADER_BYTES + 5 * 4 * 32:
                break
            assert proc.poll() is None, 'child build ended before it could be killed'
            time.sleep(0.02)
        else:
            pytest.fail('child build never started writing')
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    _assert_old_intact(path, desc)
    assert len(list(tmp_path.glob('.map.partial-*'))) == 1  # hidden, never the target
    _build(_dataset(tmp_path / 'third', 2, 2), path, overwrite=True)
    assert len(MapDatabase.open(path, verify=True)) == 2
    assert not list(tmp_path.glob('.map.*')), 'stale partial of the killed build not removed'


def test_disk_full_during_build(tmp_path, old_map, monkeypatch):
    path, desc = old_map
    real_write = database_format.ArrayStream.write
    calls = {'n': 0}

    def failing_write(self, rows):
        calls['n'] += 1
        if calls['n'] > 40:
            raise OSError(errno.ENOSPC, 'No space left on device')
        return real_write(self, rows)

    monkeypatch.setattr(database_format.ArrayStream, 'write', failing_write)
    with pytest.raises(MapDatabaseError, match='No space left.*nothing was changed'):
        _build(_dataset(tmp_path / 'new', 10, 3), path, overwrite=True)
    monkeypatch.undo()
    _assert_old_intact(path, desc)
    assert not list(tmp_path.glob('.map.*'))


def test_failed_swap_keeps_old_map(tmp_path, old_map, monkeypatch):
    path, desc = old_map

    def broken_exchange(a, b):
        raise OSError(errno.EIO, 'I/O error')

    monkeypatch.setattr(database_writer, 'exchange_paths', broken_exchange)
    with pytest.raises(MapDatabaseError, match='previous map .*unchanged'):
        _build(_dataset(tmp_path / 'new', 2, 4), path, overwrite=True)
    _assert_old_intact(path, desc)
    assert not list(tmp_path.glob('.map.*'))


def test_fallback_swap_without_renameat2(tmp_path, old_map, monkeypatch):
    path, _ = old_map
    monkeypatch.setattr(database_writer, 'exchange_paths', lambda a, b: False)
    _build(_dataset(tmp_path / 'new', 4, 5), path, overwrite=True)
    assert len(MapDatabase.open(path, verify=True)) == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ['map', 'new', 'old']


def test_unreadable_clouds_are_skipped_and_counted(tmp_path):
    from map_fakes import write_bag

    from hotfloc_core.errors import InputError
    from hotfloc_core.io import open_source

    rng = np.random.default_rng(6)
    clouds = [random_cloud(rng, 300) for _ in range(4)]
    poses = [make_transform(np.eye(3), [2.0 * i, 0, 0]) for i in range(4)]
    stamps = [i * 10**9 for i in range(4)]
    bag = write_bag(tmp_path / 'bag', 'mcap', clouds, stamps, poses, stamps, drop_z_at=(2,))
    s = _build(bag, tmp_path / 'map_bag')
    assert (s['entries'], s['skipped_unreadable']) == (3, 1)
    np.testing.assert_allclose(MapDatabase.open(tmp_path / 'map_bag').poses[:, 0, 3], [0, 2, 6])
    folder = write_folder_dataset(tmp_path / 'ds', clouds, poses, stamps)
    (folder / 'submaps' / '000001.npy').write_bytes(b'\x93NUMPY garbage')
    s = _build(folder, tmp_path / 'map_folder')
    assert (s['entries'], s['skipped_unreadable']) == (3, 1)
    with pytest.raises(InputError, match=r"lacks field\(s\) \['z'\]"):
        list(open_source(bag, skip_bad=False))
