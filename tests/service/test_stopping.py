"""Stop signals of ``scanclean serve`` (:mod:`service.stopping`) delivered to the real handler.

A Python signal handler runs in the main thread, which is the event loop's thread, between two
of its bytecodes: whatever lock that thread holds at that moment, the handler must not wait for.
These tests hold the job store's lock in the main thread when the signal arrives; a rescue timer
releases it after :data:`RESCUE_S`, so that a handler that waits for it shows up as a slow
signal instead of a test that never ends.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import uvicorn
from _svc import running_app, settings_for

from scanclean.service.jobs import JobStore
from scanclean.service.stopping import DrainingServer

pytestmark = pytest.mark.anyio

#: Seconds after which the rescue timer releases the lock the main thread holds.
RESCUE_S = 3.0
#: Longest a signal handler may take (it does no blocking work: far less in practice).
HANDLER_S = 0.5


@contextlib.contextmanager
def lock_held_by_this_thread(store: JobStore) -> Iterator[None]:
    """The store's lock, taken by this (the main) thread for the block, released by a timer
    after :data:`RESCUE_S` if the block is still running (a ``threading.Lock`` may be released
    by any thread)."""
    lock = store._lock
    lock.acquire()
    rescued = threading.Event()

    def rescue() -> None:
        rescued.set()
        lock.release()

    timer = threading.Timer(RESCUE_S, rescue)
    timer.start()
    try:
        yield
    finally:
        timer.cancel()
        timer.join()
        if not rescued.is_set():
            lock.release()


def signalled(sig: int) -> float:
    """Deliver ``sig`` to this process; seconds until its handler returned (the handler runs
    before ``raise_signal`` returns)."""
    t0 = time.monotonic()
    signal.raise_signal(sig)
    return time.monotonic() - t0


def wait_for(condition: object, timeout: float) -> float:
    """Seconds until ``condition()`` was true; fails after ``timeout``."""
    assert callable(condition)
    t0 = time.monotonic()
    while not condition():
        assert time.monotonic() - t0 < timeout, "condition not met in time"
        time.sleep(0.01)
    return time.monotonic() - t0


@contextlib.contextmanager
def quiet_default_handlers() -> Iterator[None]:
    """No-op SIGTERM and SIGINT handlers under the server's, as ``scanclean serve`` installs
    them: a signal the server re-raises after its handlers are gone must not kill pytest."""
    previous = {s: signal.signal(s, lambda signum, frame: None) for s in (15, 2)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


async def test_a_stop_signal_while_the_main_thread_holds_the_store_lock_drains_at_once(
    tmp_path: Path,
) -> None:
    """The handler called JobStore.begin_drain, which takes the store's lock: a SIGTERM that
    arrived while the main thread held it waited for ever for its own thread (here: until the
    rescue timer, 3 s). Now the handler returns at once, the store is draining and uploads
    for new jobs are refused from that moment; the rest (the executor's drain, the stop)
    follows once the lock is free; a second SIGTERM changes nothing, a SIGINT hurries."""
    settings = settings_for(tmp_path, shutdown_grace_s=30)
    async with running_app(settings) as (app, _client):
        store: JobStore = app.state.store
        server = DrainingServer(uvicorn.Config(app), app, settings)
        with quiet_default_handlers(), server.capture_signals():
            with lock_held_by_this_thread(store):
                took = signalled(signal.SIGTERM)
                assert store.draining  # /readyz says so
                assert store.upload_cutoff(replay=False).error is not None  # 503 at once
                again = signalled(signal.SIGTERM)
            assert took < HANDLER_S, f"the SIGTERM handler took {took:.2f} s"
            assert again < HANDLER_S, f"the second SIGTERM handler took {again:.2f} s"
            # No job runs: the drain is over at once and the server is told to stop.
            wait_for(lambda: server.should_exit, 10)
            assert not store._hurry.is_set()  # a repeated SIGTERM did not hurry
            with lock_held_by_this_thread(store):
                hurried = signalled(signal.SIGINT)
            assert hurried < HANDLER_S, f"the SIGINT handler took {hurried:.2f} s"
            wait_for(store._hurry.is_set, 5)


async def test_waiting_for_a_drain_another_thread_begins_never_meets_an_unstarted_thread(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """begin_drain created the drain thread under the store's lock and started it after: a
    wait_drained in another thread (the lifespan's close) could take it in between, and
    joining a thread not yet started raises "cannot join thread before it is started" (CI,
    once). Here the start is slowed by 0.3 s to hold that window open."""
    real_start = threading.Thread.start

    def slow_start(thread: threading.Thread) -> None:
        if thread.name == "drain":
            time.sleep(0.3)
        real_start(thread)

    settings = settings_for(tmp_path)
    async with running_app(settings) as (app, _client):
        store: JobStore = app.state.store
        monkeypatch.setattr(threading.Thread, "start", slow_start)
        beginner = threading.Thread(target=store.begin_drain)
        real_start(beginner)
        time.sleep(0.1)  # begin_drain is inside slow_start now
        errors: list[BaseException] = []
        try:
            store.wait_drained(10)
        except RuntimeError as error:
            errors.append(error)
        beginner.join(10)
        monkeypatch.undo()
        assert not errors, errors
        assert store.wait_drained(10)
