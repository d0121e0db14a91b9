"""The bus: ordering, both overflow policies, wildcards, end of stream, no leaks."""

from __future__ import annotations

import asyncio

import pytest

from augbot.core.bus import Bus, Overflow, Subscription, open_subscriptions
from augbot.messages import GroundTruth, SyncPoint
from augbot.topics import UWB, Topic, estimate_topic, topic_for

A = Topic("/a", GroundTruth)
B = Topic("/b", GroundTruth)
S = Topic("/estimate/x", SyncPoint)


def truth(i: int) -> GroundTruth:
    return GroundTruth(i, "t", float(i), 0.0, 0.0)


async def drain(subscription: Subscription) -> list[tuple[str, int]]:
    with subscription:
        return [(topic, message.stamp_ns) async for topic, message in subscription]


def test_per_topic_and_global_order_is_preserved() -> None:
    async def scenario() -> list[tuple[str, int]]:
        b = Bus()
        publisher = b.publisher(A, B, name="p")
        subscription = b.subscribe("/a", "/b", maxsize=4, policy=Overflow.BLOCK)
        b.start()
        consumer = asyncio.create_task(drain(subscription))
        with publisher:
            for i in range(100):
                await publisher.publish(A if i % 3 else B, truth(i))
        return await consumer

    got = asyncio.run(scenario())
    assert [stamp for _, stamp in got] == list(range(100))
    assert [t for t, s in got if s % 3 == 0] == ["/b"] * 34


def test_drop_oldest_never_waits_and_counts_each_drop() -> None:
    async def scenario() -> tuple[list[int], int, int]:
        b = Bus()
        publisher = b.publisher(A, name="p")
        subscription = b.subscribe("/a", maxsize=10, policy=Overflow.DROP_OLDEST, name="slow")
        b.start()
        with publisher:
            for i in range(25):  # nobody is consuming: a blocking queue would hang here
                await publisher.publish(A, truth(i))
        kept = [stamp for _, stamp in await drain(subscription)]
        return kept, subscription.dropped, subscription.delivered

    kept, dropped, delivered = asyncio.run(scenario())
    assert kept == list(range(15, 25))
    assert dropped == 15
    assert delivered == 25


def test_block_waits_for_the_slow_subscriber_and_loses_nothing() -> None:
    async def scenario() -> tuple[list[int], list[int]]:
        b = Bus()
        publisher = b.publisher(A, name="p")
        slow = b.subscribe("/a", maxsize=2, policy=Overflow.BLOCK, name="slow")
        b.start()
        high_water: list[int] = []

        async def consume() -> list[int]:
            out = []
            with slow:
                async for _, message in slow:
                    high_water.append(len(slow))
                    out.append(message.stamp_ns)
                    await asyncio.sleep(0)
            return out

        consumer = asyncio.create_task(consume())
        with publisher:
            for i in range(50):
                await publisher.publish(A, truth(i))
        return await consumer, high_water

    got, high_water = asyncio.run(scenario())
    assert got == list(range(50))
    assert max(high_water) <= 2


def test_wildcard_subscription_sees_every_topic() -> None:
    async def scenario() -> list[tuple[str, int]]:
        b = Bus()
        p1 = b.publisher(A, name="p1")
        p2 = b.publisher(S, name="p2")
        everything = b.subscribe("*", maxsize=100, policy=Overflow.BLOCK)
        estimates = b.subscribe("/estimate/*", maxsize=100, policy=Overflow.BLOCK)
        b.start()
        with p1, p2:
            await p1.publish(A, truth(1))
            await p2.publish(S, SyncPoint(2, "t", 0, "A"))
        got_estimates = await drain(estimates)
        assert got_estimates == [("/estimate/x", 2)]
        return await drain(everything)

    assert asyncio.run(scenario()) == [("/a", 1), ("/estimate/x", 2)]


def test_subscription_ends_only_when_every_matching_publisher_closed() -> None:
    async def scenario() -> None:
        b = Bus()
        p1 = b.publisher(A, name="p1")
        p2 = b.publisher(B, name="p2")
        unrelated = b.publisher(S, name="p3")
        subscription = b.subscribe("/a", "/b", maxsize=8, policy=Overflow.BLOCK)
        b.start()
        consumer = asyncio.create_task(drain(subscription))
        await p1.publish(A, truth(1))
        p1.close()
        p1.close()  # idempotent
        await asyncio.sleep(0)
        assert not consumer.done()  # /b may still come
        await p2.publish(B, truth(2))
        p2.close()
        assert await asyncio.wait_for(consumer, 5) == [("/a", 1), ("/b", 2)]
        assert not unrelated.closed  # an unrelated publisher does not hold it open
        unrelated.close()

    asyncio.run(scenario())


def test_subscription_before_start_does_not_end_early() -> None:
    async def scenario() -> None:
        b = Bus()
        subscription = b.subscribe("/a", maxsize=8)
        consumer = asyncio.create_task(drain(subscription))
        await asyncio.sleep(0)
        assert not consumer.done()
        publisher = b.publisher(A, name="late")
        b.start()
        await publisher.publish(A, truth(7))
        publisher.close()
        assert await asyncio.wait_for(consumer, 5) == [("/a", 7)]

    asyncio.run(scenario())


def test_publishing_an_undeclared_topic_or_after_close_is_an_error() -> None:
    async def scenario() -> None:
        b = Bus()
        publisher = b.publisher(A, name="p")
        with pytest.raises(ValueError, match="did not declare topic /b"):
            await publisher.publish(B, truth(1))
        publisher.close()
        with pytest.raises(RuntimeError, match="closed"):
            await publisher.publish(A, truth(1))

    asyncio.run(scenario())


def test_close_unsubscribes_and_releases_a_blocked_publisher() -> None:
    async def scenario() -> int:
        b = Bus()
        publisher = b.publisher(A, name="p")
        subscription = b.subscribe("/a", maxsize=1, policy=Overflow.BLOCK)
        b.start()
        await publisher.publish(A, truth(1))
        blocked = asyncio.create_task(publisher.publish(A, truth(2)))
        await asyncio.sleep(0)
        assert not blocked.done()
        subscription.close()
        subscription.close()
        await asyncio.wait_for(blocked, 5)
        assert b.subscriptions == ()
        await publisher.publish(A, truth(3))  # no subscriber: nothing to wait for
        publisher.close()
        return len(open_subscriptions())

    assert asyncio.run(scenario()) == 0


def test_open_subscriptions_reports_a_leak() -> None:
    b = Bus()
    leaked = b.subscribe("/a", name="forgotten")
    assert leaked in open_subscriptions()
    leaked.close()
    assert leaked not in open_subscriptions()


def test_topic_lookup() -> None:
    assert topic_for("/uwb") is UWB
    assert topic_for("/estimate/ekf") == estimate_topic("ekf")
    assert topic_for("/estimate/") is None
    assert topic_for("/nope") is None


def test_next_batch_takes_everything_waiting_in_order_and_ends_with_the_stream() -> None:
    async def scenario() -> tuple[list[list[int]], int]:
        b = Bus()
        publisher = b.publisher(A, B, name="p")
        subscription = b.subscribe("/a", "/b", maxsize=4, policy=Overflow.BLOCK)
        b.start()
        batches: list[list[int]] = []

        async def consume() -> None:
            with subscription:
                while batch := await subscription.next_batch(limit=3):
                    batches.append([m.stamp_ns for _, m in batch])
                    await asyncio.sleep(0)

        consumer = asyncio.create_task(consume())
        with publisher:
            for i in range(20):  # blocks whenever 4 wait: a batch frees room for all
                await publisher.publish(A if i % 2 else B, truth(i))
        await asyncio.wait_for(consumer, 5)
        return batches, subscription.dropped

    batches, dropped = asyncio.run(scenario())
    assert [s for batch in batches for s in batch] == list(range(20))
    assert max(len(batch) for batch in batches) == 3
    assert dropped == 0


def test_next_batch_every_s_gathers_what_comes_meanwhile_into_one_batch() -> None:
    """A paced consumer (the live recorder) wakes once for a burst, not once per message, and
    loses nothing; the end of the stream is not held back."""

    async def scenario() -> tuple[list[list[int]], list[float]]:
        loop = asyncio.get_running_loop()
        b = Bus()
        publisher = b.publisher(A, name="p")
        subscription = b.subscribe("/a", maxsize=100, policy=Overflow.DROP_OLDEST)
        b.start()
        batches: list[list[int]] = []
        times: list[float] = []
        first = asyncio.Event()

        async def consume() -> None:
            with subscription:
                while batch := await subscription.next_batch(every_s=0.3):
                    times.append(loop.time())
                    batches.append([m.stamp_ns for _, m in batch])
                    first.set()

        consumer = asyncio.create_task(consume())
        await publisher.publish(A, truth(0))
        await asyncio.wait_for(first.wait(), 5)
        for i in range(1, 10):  # a burst right after the first batch
            await publisher.publish(A, truth(i))
            await asyncio.sleep(0.001)
        publisher.close()
        await asyncio.wait_for(consumer, 5)
        return batches, times

    batches, times = asyncio.run(scenario())
    assert batches == [[0], list(range(1, 10))]
    assert times[1] - times[0] >= 0.29  # the burst waited for its turn


def test_a_publish_stopped_while_one_queue_is_full_still_reaches_every_subscriber() -> None:
    """A source stopped (SIGTERM cancels it) while it waits for room in one full queue: the
    subscribers before that one had the message already. Before, the rest never got it: under
    load a recording held one more least-squares estimate than the UWB frames it recorded."""

    async def scenario() -> tuple[list[int], list[int], list[int]]:
        b = Bus()
        publisher = b.publisher(A, name="source")
        first = b.subscribe("/a", maxsize=8, policy=Overflow.BLOCK, name="estimator")
        full = b.subscribe("/a", maxsize=1, policy=Overflow.BLOCK, name="recorder")
        last = b.subscribe("/a", maxsize=8, policy=Overflow.BLOCK, name="bridge")
        b.start()

        async def source() -> None:
            with publisher:
                for i in range(3):
                    await publisher.publish(A, truth(i))

        task = asyncio.create_task(source())
        for _ in range(10):  # the second message then waits for room in the full queue
            await asyncio.sleep(0)
        assert (first.delivered, full.delivered, last.delivered) == (2, 1, 1)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        return await drain(first), await drain(full), await drain(last)

    got = asyncio.run(scenario())
    assert [[stamp for _, stamp in queue] for queue in got] == [[0, 1]] * 3
