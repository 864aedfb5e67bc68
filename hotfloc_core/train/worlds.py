"""Simulator worlds for training: written where missing, before `hotfloc train` starts.

``train.generate`` (config) names seed ranges; each world is a simulator run folder
``<folder>/<preset>_<seed>`` (``hotfloc_core.sim.generate``: folders and world.json, no bags,
no aerial tiles). A world whose world.json exists is complete (the simulator writes it last) and
is kept as it is, so an interrupted generation resumes where it stopped.
"""

from __future__ import annotations

import logging
import re
import time
from dataclasses import dataclass
from pathlib import Path

from hotfloc_core.errors import ConfigError

log = logging.getLogger(__name__)

_WORLD_NAME = re.compile(r'^(?P<preset>[a-z_]+?)_(?P<seed>\d+)$')


def seed_range(text: str) -> list[int]:
    """'1000-1003,1010' -> [1000, 1001, 1002, 1003, 1010]; '' -> []."""
    out: list[int] = []
    for part in filter(None, (p.strip() for p in str(text).split(','))):
        lo, _, hi = part.partition('-')
        try:
            first, last = int(lo), int(hi or lo)
        except ValueError as exc:
            raise ConfigError(f"seed range '{part}' is not N or N-M") from exc
        if last < first:
            raise ConfigError(f"seed range '{part}' runs backwards")
        out += list(range(first, last + 1))
    return out


@dataclass(frozen=True)
class WorldJob:
    """One world to make: run folder, simulator preset and seed."""

    folder: Path
    preset: str
    seed: int

    @property
    def done(self) -> bool:
        return (self.folder / 'world.json').is_file()


def planned_worlds(train_cfg) -> list[WorldJob]:
    """Every world ``train.generate`` asks for (made or not), from a ``TrainConfig``."""
    gen = train_cfg.generate
    jobs: list[WorldJob] = []
    for seeds, folders, key in ((gen.train_seeds, train_cfg.data, 'train.data'),
                                (gen.fusion_seeds, train_cfg.polar.fusion_data,
                                 'train.polar.fusion_data')):
        seeds = seed_range(seeds)
        if not seeds:
            continue
        if not folders:
            raise ConfigError(f'train.generate: seeds given but {key} names no folder to '
                              'write the worlds into')
        jobs += [WorldJob(Path(folders[0]) / f'{gen.preset}_{s}', gen.preset, s) for s in seeds]
    if gen.val_worlds:
        for path in train_cfg.val_data:
            m = _WORLD_NAME.match(Path(path).name)
            if m is None:
                raise ConfigError(f"train.generate.val_worlds: validation folder '{path}' is "
                                  'not named <preset>_<seed> (e.g. mixed_2000)')
            jobs.append(WorldJob(Path(path), m['preset'], int(m['seed'])))
    return jobs


def ensure_worlds(train_cfg, progress: bool = True) -> list[WorldJob]:
    """Write the missing worlds of ``planned_worlds`` (progress bar); returns those written."""
    gen = train_cfg.generate
    return write_worlds(planned_worlds(train_cfg), gen.sessions, gen.submaps, progress)


def write_worlds(jobs: list[WorldJob], sessions: int, submaps: int,
                 progress: bool = True) -> list[WorldJob]:
    """Simulate each of ``jobs`` that is not done yet (``sessions`` x ``submaps`` submaps, no
    bags, no aerial tiles; progress bar, one log line per world); returns those written."""
    from hotfloc_core.sim import generate
    from hotfloc_core.sim.presets import PRESET_NAMES

    jobs = [j for j in jobs if not j.done]
    if not jobs:
        return []
    bad = sorted({j.preset for j in jobs} - set(PRESET_NAMES))
    if bad:
        raise ConfigError(f'train.generate: unknown simulator preset(s) {bad}; one of '
                          f'{list(PRESET_NAMES)}')
    log.info('generating %d missing training worlds', len(jobs))
    if progress:
        from tqdm import tqdm

        jobs_iter = tqdm(jobs, desc='training worlds', unit='world')
    else:
        jobs_iter = jobs
    for job in jobs_iter:
        t0 = time.perf_counter()
        generate(job.folder, job.preset, job.seed, num_sessions=sessions, num_submaps=submaps,
                 write_bags=False, aerial=False, summary=False)
        log.info('%s: %.1f s', job.folder, time.perf_counter() - t0)
    return jobs
