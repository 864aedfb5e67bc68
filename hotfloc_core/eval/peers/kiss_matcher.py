"""KISS-Matcher global registration (PyPI kiss-matcher) as a peer of our registration head."""

from __future__ import annotations

import contextlib
import os
import sys

import numpy as np

from hotfloc_core.errors import InputError
from hotfloc_core.geometry import make_transform


@contextlib.contextmanager
def _quiet_stdout():
    """KISS-Matcher prints warnings to C stdout; route fd 1 to /dev/null meanwhile."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def kiss_matcher(source: np.ndarray, target: np.ndarray, voxel_m: float = 0.4
                 ) -> tuple[np.ndarray, dict]:
    """Register (N, 3) ``source`` onto (M, 3) ``target`` (metres).

    Returns (T_target_source (4, 4) float64, info {'valid', 'inliers'}); an invalid solution is
    still returned (KISS-Matcher's estimate) with valid False.
    """
    try:
        from kiss_matcher import KISSMatcher, KISSMatcherConfig
    except ImportError as exc:  # pragma: no cover - in requirements.txt
        raise InputError('kiss-matcher is not installed; the kiss_matcher peer needs it') from exc
    if len(source) < 10 or len(target) < 10:
        raise InputError('kiss_matcher needs at least 10 points per cloud')
    src = np.ascontiguousarray(source, dtype=np.float32).reshape(-1, 3)
    tgt = np.ascontiguousarray(target, dtype=np.float32).reshape(-1, 3)
    with _quiet_stdout():
        matcher = KISSMatcher(KISSMatcherConfig(voxel_size=float(voxel_m)))
        sol = matcher.estimate(src, tgt)
        inliers = int(matcher.get_num_final_inliers())
    T = make_transform(np.asarray(sol.rotation, dtype=np.float64),
                       np.asarray(sol.translation, dtype=np.float64).reshape(3))
    return T, {'valid': bool(sol.valid), 'inliers': inliers}
