"""The loop side of an agent process without a network: the driver's timers (one loop timer under
many deadlines) and the inbox that hands each item to the runtime as it is handed over."""

from __future__ import annotations

import asyncio

import pytest

from dorl_runtime.agent.process import _STOP, ZenohDriver, _Inbox


class _Fired:
    """A driver's queue: records the timers that fire; resolves `until` when `last` fires."""

    def __init__(self, loop, last) -> None:
        self.tokens: list = []
        self.last = last
        self.until = loop.create_future()

    def put_nowait(self, item) -> None:
        assert item[0] == "timer"
        self.tokens.append(item[1])
        if item[1] == self.last:
            self.until.set_result(None)


def _run(coro):
    return asyncio.run(asyncio.wait_for(coro, timeout=10))


def test_timers_fire_once_in_deadline_order_and_cancelled_or_rearmed_ones_as_told():
    async def main():
        loop = asyncio.get_running_loop()
        fired = _Fired(loop, "last")
        d = ZenohDriver(None, loop, fired)
        # GIVEN timers armed out of order, one cancelled, one re-armed later, one re-armed earlier
        d.set_timer("c", 0.06)
        d.set_timer("a", 0.02)
        d.set_timer("gone", 0.01)
        d.set_timer("b", 0.04)
        d.set_timer("later", 0.001)
        d.cancel_timer("gone")
        d.set_timer("later", 0.08)  # re-armed: the first deadline no longer counts
        d.set_timer("sooner", 0.2)
        d.set_timer("sooner", 0.03)
        d.set_timer("last", 0.1)
        d.cancel_timer("never armed")
        # WHEN the last one has fired
        await fired.until
        # THEN each fired once, in deadline order, and the cancelled one never
        assert fired.tokens == ["a", "sooner", "b", "c", "later", "last"]
        assert d._deadlines == {} and d._wake is None

    _run(main())


def test_timers_armed_while_one_fires_and_cancel_all():
    async def main():
        loop = asyncio.get_running_loop()
        fired = _Fired(loop, "second")
        d = ZenohDriver(None, loop, fired)

        def put_nowait(item):  # the runtime arms its next wait while handling a timer
            _Fired.put_nowait(fired, item)
            if item[1] == "first":
                d.set_timer("second", 0.01)

        fired.put_nowait = put_nowait
        d.set_timer("first", 0.01)
        await fired.until
        assert fired.tokens == ["first", "second"]
        d.set_timer("x", 0.01)
        d.cancel_all()
        assert d._deadlines == {} and d._wake is None

    _run(main())


def test_the_inbox_hands_items_over_in_order_after_the_early_ones_and_stops():
    async def main():
        loop = asyncio.get_running_loop()
        inbox = _Inbox(loop)
        seen = []
        # GIVEN items that come before the runtime serves (a drone fetching its weights)
        inbox.put_nowait(("epos", "k", b"1"))
        inbox.put_nowait(("alive", "k", False))
        assert seen == []
        # WHEN it serves, and more come through the loop as Zenoh's threads hand them over
        inbox.serve(lambda item: seen.append(item) or item != ("ctl", "stop", b""))
        loop.call_soon_threadsafe(inbox.put_nowait, ("epos", "k", b"2"))
        loop.call_soon_threadsafe(inbox.put_nowait, ("ctl", "stop", b""))  # the runtime is told to stop
        loop.call_soon_threadsafe(inbox.put_nowait, ("epos", "k", b"3"))
        await inbox.stopped
        await asyncio.sleep(0)  # the handle after the stop has run too
        # THEN the early ones came first, in order, and nothing after the stop
        assert [i[2] for i in seen] == [b"1", False, b"2", b""]

    _run(main())


@pytest.mark.parametrize("before_serve", [True, False])
def test_a_stop_from_a_signal_ends_the_inbox(before_serve):
    async def main():
        loop = asyncio.get_running_loop()
        inbox = _Inbox(loop)
        seen = []
        if not before_serve:
            inbox.serve(lambda item: seen.append(item) or True)
        inbox.put_nowait(("epos", "k", b"1"))
        inbox.put_nowait(_STOP)
        inbox.put_nowait(("epos", "k", b"2"))
        if before_serve:
            inbox.serve(lambda item: seen.append(item) or True)
        await inbox.stopped
        # an item handed over before the stop is handled (once the runtime serves); none after it
        assert seen == [("epos", "k", b"1")]

    _run(main())
