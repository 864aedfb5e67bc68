"""A one-item mailbox between ROS callbacks and the worker thread (latest wins, never blocks).

``put`` replaces an item the worker has not taken yet and reports it as dropped, so the worker
always processes the newest submap and the queue is bounded at one item by construction.
"""

from __future__ import annotations

import threading
from typing import Any


class LatestSlot:
    """Thread-safe single-slot buffer; ``put`` never blocks, ``get`` waits up to a timeout."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Any = None
        self._full = False
        self._closed = False

    def put(self, item: Any) -> bool:
        """Store ``item``; returns True when an unprocessed older item was overwritten."""
        with self._cond:
            dropped = self._full
            self._item, self._full = item, True
            self._cond.notify()
            return dropped

    def get(self, timeout: float | None = None) -> Any:
        """Take the item (None after ``timeout`` seconds or once closed)."""
        with self._cond:
            if not self._full and not self._closed:
                self._cond.wait(timeout)
            if not self._full:
                return None
            item, self._item, self._full = self._item, None, False
            return item

    def close(self) -> None:
        """Wake any waiting ``get`` (it returns the pending item, or None)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed
