"""Work the web thread hands to the executor's thread (rclpy entities, the bag writer, service calls)."""
from __future__ import annotations

import asyncio
import queue
from collections.abc import Callable

from rclpy.node import Node


class RosThread:
    """Runs callables on the executor's thread, for the web thread: rclpy entities are created and
    destroyed there, and the bag writer is only touched there, never while a callback writes."""

    def __init__(self, node: Node) -> None:
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._node = node
        self._guard = node.create_guard_condition(self._drain)

    def submit(self, fn: Callable[[], None]) -> None:
        self._queue.put(fn)
        self._guard.trigger()

    def call(self, loop: asyncio.AbstractEventLoop, fn: Callable):
        """An asyncio future (of ``loop``) for ``fn()`` run on the executor thread."""
        fut = loop.create_future()

        def run() -> None:
            try:
                result, error = fn(), None
            except Exception as exc:  # handed to the awaiting coroutine, which reports it
                result, error = None, exc
            resolve(loop, fut, result, error)

        self.submit(run)
        return fut

    def _drain(self) -> None:
        while True:
            try:
                fn = self._queue.get_nowait()
            except queue.Empty:
                return
            try:
                fn()
            except Exception as exc:
                self._node.get_logger().error(f"cockpit: {type(exc).__name__}: {exc}")


def resolve(loop: asyncio.AbstractEventLoop, fut, result=None, error: BaseException | None = None) -> None:
    def apply() -> None:
        if fut.done():
            return
        if error is not None:
            fut.set_exception(error)
        else:
            fut.set_result(result)

    try:
        loop.call_soon_threadsafe(apply)
    except RuntimeError:  # the web loop is already closed (shutdown): nobody waits any more
        pass
