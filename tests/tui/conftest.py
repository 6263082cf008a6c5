"""Helpers of the dashboard tests: waiting on the app without sleeping."""

from __future__ import annotations

import asyncio
import functools
import time
from collections.abc import Callable, Coroutine
from typing import Any

from textual.pilot import Pilot

from groundstation.tui.app import DashboardApp


async def until(
    pilot: Pilot[None], condition: Callable[[], bool], *, timeout_s: float = 30.0
) -> None:
    """Let the app process messages until ``condition()`` holds (bounded, no sleep;
    the bound only ends a test that would otherwise hang, on any machine's speed)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"condition not met within {timeout_s} s")
        await pilot.pause()


async def settled(pilot: Pilot[None], app: DashboardApp) -> None:
    """Wait until every queued operator command came back, then show the latest snapshot."""
    await until(pilot, lambda: app.commands_in_flight == 0)
    app.refresh_snapshot()
    await pilot.pause()


def screen_text(app: DashboardApp) -> str:
    """What the terminal shows, as plain text (one line per row)."""
    return "\n".join(strip.text for strip in app.screen._compositor.render_strips())


def run_async(test: Callable[..., Coroutine[Any, Any, None]]) -> Callable[..., None]:
    """Run an async test with ``asyncio.run`` (the project has no asyncio pytest plugin)."""

    @functools.wraps(test)
    def wrapper(*args: Any, **kwargs: Any) -> None:
        asyncio.run(test(*args, **kwargs))

    return wrapper
