"""LRU cache of map entries as the localiser uses them: local features read from the database
and the registration head's per-cloud preparation (``RegistrationHead.prepare``).

Consecutive queries of a moving robot retrieve mostly the same map entries, so a small cache
saves the float16 -> float32 feature reads of the retrieve stage and, per registered candidate,
the geometric embedding and leading self-attention of the registration transformer. Keyed by
entry index for one database at a time (another database object clears it). Thread-safe.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

from hotfloc_core.types import LevelFeatures


class CandidateCache:
    """``size`` entries (0 disables caching); each holds [levels, prepared or None]."""

    def __init__(self, size: int = 32) -> None:
        self.size = max(0, int(size))
        self._entries: OrderedDict[int, list] = OrderedDict()
        self._db = None
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    def _slot(self, db, i: int) -> list | None:
        if db is not self._db:
            self._entries.clear()
            self._db = db
        slot = self._entries.get(i)
        if slot is not None:
            self._entries.move_to_end(i)
        return slot

    def levels(self, db, i: int, device) -> list[LevelFeatures]:
        """Entry ``i``'s levels (``db.levels(i, device)``), the same objects while cached."""
        i = int(i)
        with self._lock:
            slot = self._slot(db, i)
            if slot is not None:
                self.hits += 1
                return slot[0]
            self.misses += 1
        levels = db.levels(i, device)
        if self.size:
            with self._lock:
                self._entries[i] = [levels, None]
                while len(self._entries) > self.size:
                    self._entries.popitem(last=False)
        return levels

    def prepared(self, db, i: int, levels: list[LevelFeatures], head):
        """``head.prepare(levels)`` for entry ``i``, computed once while the entry is cached."""
        i = int(i)
        with self._lock:
            slot = self._slot(db, i)
            if slot is not None and slot[1] is not None and slot[0] is levels:
                return slot[1]
        prep = head.prepare(levels)
        with self._lock:
            slot = self._entries.get(i)
            if slot is not None and slot[0] is levels:
                slot[1] = prep
        return prep

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()
            self._db = None
