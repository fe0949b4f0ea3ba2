"""Warm-start sessions (the `ragdp-warm` sampler): per robot, the last chunk the server gave it,
so that its next call can start from it (ragdp/warm.py).

Bounded and expiring: at most `capacity` sessions, the least recently used dropped first, and a
session not used for `ttl_s` seconds is forgotten. A session is keyed by the client's session
id *and* the policy *and* the caller's API key (when the server has keys): one robot's chunk
never warm-starts another client's request, and a session never crosses policies. Used only on
the event loop (no lock).
"""

from __future__ import annotations

import hashlib
import time
from collections import OrderedDict

from ragdp.warm import Previous

MAX_SESSION_ID = 128


class SessionStore:
    def __init__(self, capacity: int = 4096, ttl_s: float = 60.0):
        self.capacity, self.ttl_s = capacity, ttl_s
        self._items: OrderedDict[tuple, tuple[float, Previous]] = OrderedDict()

    @staticmethod
    def key(session: str, policy: str, caller: str | None = None) -> tuple:
        owner = hashlib.sha256(caller.encode()).hexdigest()[:16] if caller else ""
        return (owner, policy, session)

    def get(self, key: tuple) -> Previous | None:
        item = self._items.get(key)
        if item is None:
            return None
        seen, previous = item
        if time.monotonic() - seen > self.ttl_s:
            del self._items[key]
            return None
        return previous

    def put(self, key: tuple, previous: Previous) -> None:
        self._items[key] = (time.monotonic(), previous)
        self._items.move_to_end(key)
        while len(self._items) > self.capacity:
            self._items.popitem(last=False)

    def drop(self, key: tuple) -> None:
        self._items.pop(key, None)

    def __len__(self) -> int:
        return len(self._items)
