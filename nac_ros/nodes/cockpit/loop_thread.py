"""An asyncio loop in a thread of its own, beside rclpy's: started and stopped from the ROS thread,
handed work with :meth:`LoopThread.post`."""
from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable


class LoopThread:
    """The loop's thread; a subclass serves in ``_serve(host, port)`` (returning the bound address) and
    releases everything in ``_cleanup()``."""

    loop: asyncio.AbstractEventLoop | None = None
    thread: threading.Thread | None = None

    async def _serve(self, host: str, port: int) -> tuple[str, int]:
        raise NotImplementedError

    async def _cleanup(self) -> None:
        raise NotImplementedError

    # --- lifecycle (called from the ROS thread) ------------------------------------------------
    def start(self, host: str, port: int) -> tuple[str, int]:
        """Bind and serve in a new thread; returns the bound address. OSError if it cannot bind."""
        ready: dict = {}
        started = threading.Event()

        def main() -> None:
            loop = asyncio.new_event_loop()
            self.loop = loop
            try:
                ready["address"] = loop.run_until_complete(self._serve(host, port))
            except OSError as exc:
                ready["error"] = exc
                started.set()
                loop.run_until_complete(self._cleanup())
                loop.close()
                return
            started.set()
            try:
                loop.run_forever()
            finally:
                loop.run_until_complete(self._cleanup())
                loop.close()

        self.thread = threading.Thread(target=main, name="cockpit-web", daemon=True)
        self.thread.start()
        started.wait()
        if "error" in ready:
            self.thread.join()
            raise ready["error"]
        return ready["address"]

    def stop(self) -> None:
        if self.loop is None or self.thread is None or not self.thread.is_alive():
            return
        try:
            self.loop.call_soon_threadsafe(self.loop.stop)
        except RuntimeError:
            return
        self.thread.join(timeout=10)

    def post(self, fn: Callable, *args) -> None:
        """Run ``fn(*args)`` on the web loop (from ROS callbacks)."""
        loop = self.loop
        if loop is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(fn, *args)
            except RuntimeError:  # closed between the check and the call
                pass
