"""An LRU cache of decoded episodes bounded by a memory budget in bytes."""
from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Callable, Hashable

from cliport.data.episode import Episode

__all__ = ["EpisodeCache"]


class EpisodeCache:
    """Keeps recently used episodes in memory while their total size stays within ``max_bytes``.

    Inside DataLoader worker processes each worker holds its own cache; the budget is then
    split evenly between the workers, so ``max_bytes`` bounds the total over all of them. An
    episode larger than the (per-process) budget is returned without being cached. Pickling the
    cache (which DataLoader does when it starts workers) drops its contents.
    """

    def __init__(self, max_bytes: int = 2 << 30):
        if max_bytes < 0:
            raise ValueError(f"cache max_bytes must be >= 0, got {max_bytes}")
        self.max_bytes = int(max_bytes)
        self._items: OrderedDict[Hashable, tuple[Episode, int]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def __getstate__(self):
        return {"max_bytes": self.max_bytes}

    def __setstate__(self, state):
        self.__init__(state["max_bytes"])

    @property
    def budget(self) -> int:
        """The budget of this process (``max_bytes`` divided among DataLoader workers)."""
        try:
            from torch.utils.data import get_worker_info

            info = get_worker_info()
        except ImportError:  # pragma: no cover
            info = None
        return self.max_bytes // info.num_workers if info is not None else self.max_bytes

    @property
    def nbytes(self) -> int:
        return self._bytes

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, key) -> bool:
        return key in self._items

    def get(self, key: Hashable, load: Callable[[], Episode]) -> Episode:
        with self._lock:
            item = self._items.get(key)
            if item is not None:
                self._items.move_to_end(key)
                self.hits += 1
                return item[0]
        self.misses += 1
        ep = load()
        size = ep.nbytes
        budget = self.budget
        if size > budget:
            return ep
        with self._lock:
            if key in self._items:
                return self._items[key][0]
            while self._items and self._bytes + size > budget:
                _, (_, old) = self._items.popitem(last=False)
                self._bytes -= old
            self._items[key] = (ep, size)
            self._bytes += size
        return ep

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._bytes = 0
