"""qball_common.bus.ThreadedPublisher: offline it never blocks its owner, keeps flushing (so
the owner's rings are drained and counted) and stops within its bound."""
from __future__ import annotations

import threading
from dataclasses import dataclass

import pytest

from qball_common.bus import ThreadedPublisher
from qball_common.net import free_tcp_port

import zenoh  # noqa: E402,F401  (a core dependency: never skipped)


@dataclass(frozen=True)
class _Settings:
    connect: tuple
    mode: str = "client"
    flush_s: float = 0.01
    retry_s: float = 0.2


@dataclass
class _Stats:
    session_opens: int = 0
    publish_errors: int = 0


class _Counter(ThreadedPublisher):
    unaffected = "nothing is affected"

    def __init__(self, endpoint: str):
        self.prefix = "qball/test"
        self.settings = _Settings(connect=(endpoint,))
        self.stats = _Stats()
        self.offline_flushes = 0
        self.flushed = threading.Event()
        self._start(True, "test-bus")

    def _declare(self, session):
        return {}, []

    def _flush(self, pubs):
        if pubs is None:
            self.offline_flushes += 1
            if self.offline_flushes >= 3:
                self.flushed.set()


def test_offline_the_publisher_flushes_and_closes(caplog):
    pub = _Counter(f"tcp/127.0.0.1:{free_tcp_port()}")  # no router listens there
    assert pub.flushed.wait(30.0)
    assert not pub.connected and pub.stats.session_opens == 0
    pub.close(timeout_s=10.0)
    assert pub._thread is None
    assert any("nothing is affected" in r.getMessage() for r in caplog.records)


def test_a_failing_put_is_counted_not_raised():
    class _Broken:
        def put(self, data):
            raise RuntimeError("gone")

    pub = _Counter.__new__(_Counter)
    pub.stats = _Stats()
    assert pub._put(_Broken(), b"x") is False
    assert pub.stats.publish_errors == 1
