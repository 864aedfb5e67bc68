"""CandidateCache: LRU of map entries' levels and registration preparations."""

import numpy as np
import torch

from hotfloc_core.candidate_cache import CandidateCache
from hotfloc_core.model.oracle_levels import oracle_pair
from hotfloc_core.model.registration import RegistrationHead


class CountingDb:
    def __init__(self):
        self.reads = []

    def levels(self, i, device='cpu'):
        self.reads.append(i)
        return [object()]


class CountingHead:
    def __init__(self):
        self.calls = 0

    def prepare(self, levels):
        self.calls += 1
        return {'n': self.calls}


def test_lru_returns_the_same_objects_evicts_oldest_and_clears_on_another_db():
    cache, db = CandidateCache(2), CountingDb()
    a = cache.levels(db, 1, 'cpu')
    assert cache.levels(db, 1, 'cpu') is a and db.reads == [1]
    cache.levels(db, 2, 'cpu')
    cache.levels(db, 1, 'cpu')             # 1 is now the most recent
    cache.levels(db, 3, 'cpu')             # evicts 2
    cache.levels(db, 1, 'cpu')
    cache.levels(db, 2, 'cpu')
    assert db.reads == [1, 2, 3, 2] and (cache.hits, cache.misses) == (3, 4)
    other = CountingDb()
    assert cache.levels(other, 1, 'cpu') is not a and other.reads == [1]
    off, db2 = CandidateCache(0), CountingDb()
    off.levels(db2, 5, 'cpu')
    off.levels(db2, 5, 'cpu')
    assert db2.reads == [5, 5]


def test_preparation_is_computed_once_per_cached_entry():
    cache, db, head = CandidateCache(4), CountingDb(), CountingHead()
    lv = cache.levels(db, 7, 'cpu')
    p1 = cache.prepared(db, 7, lv, head)
    assert cache.prepared(db, 7, lv, head) is p1 and head.calls == 1
    assert cache.prepared(db, 7, [object()], head) is not p1   # other levels: not the entry's
    cache.clear()
    assert cache.prepared(db, 7, lv, head)['n'] == 3


def test_prepared_candidate_registers_exactly_like_a_fresh_one():
    torch.manual_seed(0)
    head = RegistrationHead([32, 32, 32])
    q, c, _ = oracle_pair(2)
    want = head.register(q, c)
    got = head.register(q, c, cand_prepared=head.prepare(c))
    np.testing.assert_array_equal(got.T_cand_query, want.T_cand_query)
    assert got.inlier_count == want.inlier_count and got.fitness == want.fitness
