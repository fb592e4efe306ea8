"""experiments.interrupts: the first Ctrl-C / SIGTERM of a sweep is a request honoured at the next
safe point, a second one stops at once, and the old handlers come back after the sweep."""

import signal

import pytest

from experiments import interrupts


def test_first_signal_asks_second_stops_at_once():
    said = []
    req = interrupts.StopRequest(said.append)
    req.check()  # nothing asked yet: no stop
    req.handler(signal.SIGTERM, None)
    assert req.reason == "SIGTERM" and "stopping once the chunk in flight is checkpointed" in said[0]
    with pytest.raises(KeyboardInterrupt, match="SIGTERM"):
        req.check()
    with pytest.raises(KeyboardInterrupt, match="SIGINT again"):
        req.handler(signal.SIGINT, None)


def test_deferred_installs_and_restores_handlers():
    # Python's own SIGINT handler, whatever this process inherited (a job started in the background
    # by a shell without job control inherits SIGINT ignored, which `deferred` rightly leaves alone)
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        req = interrupts.StopRequest(lambda _: None)
        with interrupts.deferred(req):
            assert signal.getsignal(signal.SIGINT) == req.handler
            assert signal.getsignal(signal.SIGTERM) == req.handler
            signal.raise_signal(signal.SIGINT)  # delivered to the request: no KeyboardInterrupt here
            assert req.reason == "SIGINT"
        assert {s: signal.getsignal(s) for s in before} == before
    finally:
        signal.signal(signal.SIGINT, inherited)


def test_an_ignored_signal_stays_ignored():
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        req = interrupts.StopRequest(lambda _: None)
        with interrupts.deferred(req):
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            assert signal.getsignal(signal.SIGTERM) == req.handler
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, old)
