"""Zenoh callbacks that hand what arrives to an asyncio loop, for every process of a swarm (drones,
the world service, the learner service).

Zenoh runs callbacks on its own threads. A callback here does one thing: copy what it got and put
it on the loop's queue with `call_soon_threadsafe`. It never calls Zenoh (that can deadlock the
session) and never touches the process's state; everything else happens on the loop.
"""

from __future__ import annotations

import asyncio

import zenoh


def sample_bridge(loop: asyncio.AbstractEventLoop, queue: asyncio.Queue, channel: str):
    """Samples as (channel, key, payload bytes)."""

    def callback(sample) -> None:
        try:
            item = (channel, str(sample.key_expr), bytes(sample.payload.to_bytes()))
            loop.call_soon_threadsafe(queue.put_nowait, item)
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


def query_bridge(loop: asyncio.AbstractEventLoop, queue: asyncio.Queue, tag: str):
    """Queries as (tag, payload bytes, query); the loop replies and finalizes the query (zenoh 1.x
    sends a query's final response when the Query is dropped)."""

    def callback(query) -> None:
        try:
            payload = bytes(query.payload.to_bytes()) if query.payload is not None else b""
            loop.call_soon_threadsafe(queue.put_nowait, (tag, payload, query))
        except RuntimeError:  # the loop is closed: finalize the query so its querier is not kept waiting
            query.drop()

    return callback
