"""Warm-start sessions (the `ragdp-warm` sampler): per robot, the last chunk the server gave it,
so that its next call can start from it (ragdp/warm.py).

Bounded and expiring: at most `capacity` sessions, the least recently used dropped first, at most
`per_caller` of them one caller's (a caller over its share drops its own oldest, so one client
cannot evict every robot's warm start), and a session not used for `ttl_s` seconds is
forgotten. A session is keyed by the client's session id *and* the policy *and* the caller
(the authenticated key, not the header's text, at the client's address:
`service.front.caller`): one robot's chunk never warm-starts another client's request, and a
session never crosses policies. Used only on the event loop (no lock).
"""

from __future__ import annotations

import hashlib
import time
from collections import OrderedDict

from ragdp.warm import Previous

MAX_SESSION_ID = 128


class SessionStore:
    def __init__(self, capacity: int = 4096, ttl_s: float = 60.0, per_caller: int | None = None):
        self.capacity, self.ttl_s = capacity, ttl_s
        self.per_caller = per_caller or capacity
        self._items: OrderedDict[tuple, tuple[float, Previous]] = OrderedDict()
        self._owned: dict[str, OrderedDict[tuple, None]] = {}   # per caller, oldest first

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
            self.drop(key)
            return None
        return previous

    def put(self, key: tuple, previous: Previous) -> None:
        """Keep `previous` for `key`; a caller over its share loses its own least recently
        used session, never another caller's."""
        owned = self._owned.setdefault(key[0], OrderedDict())
        if key not in owned and len(owned) >= self.per_caller:
            self.drop(next(iter(owned)))
        self._items[key] = (time.monotonic(), previous)
        self._items.move_to_end(key)
        owned[key] = None
        owned.move_to_end(key)
        while len(self._items) > self.capacity:
            self.drop(next(iter(self._items)))

    def drop(self, key: tuple) -> None:
        if self._items.pop(key, None) is not None:
            owned = self._owned.get(key[0])
            if owned is not None:
                owned.pop(key, None)
                if not owned:
                    del self._owned[key[0]]

    def owned(self, caller: str | None) -> int:
        """Sessions held by `caller`."""
        return len(self._owned.get(self.key("", "", caller)[0], ()))

    def __len__(self) -> int:
        return len(self._items)
