"""The rule that puts the PIV strips on threads discounts this process's own load.

The 1-minute load average counts the process's own threads, so a rule on the raw figure turned
the threads off against the process's own earlier passes (benchmarks/piv.py on an otherwise idle
2-core machine: load 2.3 from the benchmark itself, multi-pass 1.87x slower in turn).
"""

import os
import time

import pytest

from piv import _correlate


@pytest.fixture
def two_cores(monkeypatch):
    monkeypatch.setattr(_correlate, "_n_strips", lambda: 2)
    monkeypatch.setattr(_correlate, "_cores", lambda: 2)


def _busy(seconds):
    end = time.process_time() + seconds
    while time.process_time() < end:
        pass


def test_own_load_measures_this_process(monkeypatch):
    """About one busy core while the calling thread spins (less when other processes take
    turns on it), about none while it sleeps."""
    monkeypatch.setattr(_correlate, "_OWN_CPU", [(time.monotonic(), time.process_time())])
    _busy(1.2)
    assert 0.3 <= _correlate._own_load() <= 2.05  # wall > CPU time on a busy machine
    monkeypatch.setattr(_correlate, "_OWN_CPU", [(time.monotonic(), time.process_time())])
    time.sleep(1.2)
    assert _correlate._own_load() <= 0.3


@pytest.mark.parametrize("load, own, threads", [
    (0.2, 0.0, True),    # idle machine, fresh process
    (2.3, 2.0, True),    # the load is this process's own: threads stay on
    (2.3, 0.0, True),    # others keep both cores busy: two threads still win a larger share
    (3.5, 0.0, True),    # others' load under twice the cores: threads
    (4.5, 0.5, False),   # others' load 4 = twice the cores: in turn
    (7.0, 0.0, False),   # saturated: the threads would wait for each other's time slices
])
def test_threads_when_other_processes_leave_cores_idle(two_cores, monkeypatch, load, own,
                                                       threads):
    monkeypatch.setattr(os, "getloadavg", lambda: (load, load, load))
    monkeypatch.setattr(_correlate, "_own_load", lambda: own)
    assert _correlate._in_parallel() is threads


def test_one_strip_never_threads(monkeypatch):
    monkeypatch.setattr(_correlate, "_n_strips", lambda: 1)
    assert _correlate._in_parallel() is False
