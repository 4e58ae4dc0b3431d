"""Zenoh callbacks that hand what arrives to an asyncio loop, for every process of a swarm (drones,
the world service, the learner service).

Zenoh runs callbacks on its own threads. A callback here does one thing: copy what it got and put
it on the loop's queue with `call_soon_threadsafe`. It never calls Zenoh (that can deadlock the
session) and never touches the process's state; everything else happens on the loop.
"""

from __future__ import annotations

import asyncio
import threading

import zenoh

INBOX_BYTES = 32 << 20  # what a process's samples may hold waiting for its loop


class ByteBudget:
    """The bytes of the samples waiting for a process's loop, bounded: a flood faster than the
    loop must not grow the process without bound. Beyond `max_bytes` a sample is dropped on
    Zenoh's thread and counted; the loop gives back what it took (`taken`)."""

    def __init__(self, max_bytes: int = INBOX_BYTES) -> None:
        self.max_bytes = max_bytes
        self.waiting = 0
        self.dropped = 0
        self._lock = threading.Lock()

    def admit(self, n: int) -> bool:
        with self._lock:
            if self.waiting + n > self.max_bytes:
                self.dropped += 1
                return False
            self.waiting += n
            return True

    def taken(self, n: int) -> int:
        """The loop took a payload of `n` bytes: its room back, and the samples dropped since the
        last call (for the caller to count)."""
        with self._lock:
            self.waiting -= n
            dropped, self.dropped = self.dropped, 0
            return dropped


def sample_bridge(loop: asyncio.AbstractEventLoop, queue: asyncio.Queue, channel: str,
                  budget: ByteBudget | None = None):
    """Samples as (channel, key, payload bytes); with a `budget`, the loop calls `taken` with
    each payload's length once it took the item."""

    def callback(sample) -> None:
        try:
            payload = bytes(sample.payload.to_bytes())
            if budget is not None and not budget.admit(len(payload)):
                return
            loop.call_soon_threadsafe(queue.put_nowait, (channel, str(sample.key_expr), payload))
        except RuntimeError:  # the loop is closed: the process is shutting down
            pass

    return callback


def liveliness_bridge(loop: asyncio.AbstractEventLoop, queue: asyncio.Queue):
    """Liveliness samples as ("alive", key, deleted)."""

    def callback(sample) -> None:
        try:
            item = ("alive", str(sample.key_expr), sample.kind == zenoh.SampleKind.DELETE)
            loop.call_soon_threadsafe(queue.put_nowait, item)
        except RuntimeError:  # the loop is closed: the process is shutting down
            pass

    return callback


def query_bridge(loop: asyncio.AbstractEventLoop, queue: asyncio.Queue, tag: str,
                 budget: ByteBudget | None = None):
    """Queries as (tag, payload bytes, query); the loop replies and finalizes the query (zenoh 1.x
    sends a query's final response when the Query is dropped). Beyond a `budget`, a query is
    finalized unanswered at once (its querier asks again) and counted."""

    def callback(query) -> None:
        try:
            payload = bytes(query.payload.to_bytes()) if query.payload is not None else b""
            if budget is not None and not budget.admit(len(payload)):
                query.drop()
                return
            loop.call_soon_threadsafe(queue.put_nowait, (tag, payload, query))
        except RuntimeError:  # the loop is closed: finalize the query so its querier is not kept waiting
            query.drop()

    return callback
