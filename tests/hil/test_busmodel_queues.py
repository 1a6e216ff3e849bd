"""The bus model's delay jitter and transmit-queue bound, against what the
parameters promise: a delay fault's extra latency is uniform on
[delay, delay + jitter]; a sender's queue holds exactly tx_queue_frames."""

from __future__ import annotations

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from engine.hil_params import BusFault
from hil.busmodel import Arbiter, BusParams, ModeledBus


@pytest.fixture
def wire():
    a = can.Bus(interface="virtual", channel="bq", preserve_timestamps=True)
    b = can.Bus(interface="virtual", channel="bq", preserve_timestamps=True)
    yield a
    a.shutdown()
    b.shutdown()


def frame(cob: int) -> can.Message:
    return can.Message(arbitration_id=cob, data=bytes(8), is_extended_id=False)


@pytest.mark.parametrize("seed", [0, 7])
def test_delay_jitter_is_uniform_between_delay_and_delay_plus_jitter(wire, seed):
    delay, jitter, n = 1e-3, 4e-4, 400
    arb = Arbiter(BusParams(seed=seed, faults=(BusFault(kind="delay", node=1, delay_s=delay,
                                                        jitter_s=jitter),)))  # fmt: skip
    arb.passthrough = False
    clock = {"t": 0.0}
    bus = ModeledBus(wire, arb, False, clock=lambda: clock["t"])
    extra = []
    for k in range(n):  # 10 ms apart: the bus is free, the frame starts when it is ready
        clock["t"] = k * 10e-3
        bus.send(frame(0x181))
        (rec,) = arb.flush()
        assert rec.fate == "delayed"
        extra.append(rec.t_start - clock["t"])
    u = (np.array(extra) - delay) / jitter
    assert u.min() >= -1e-9 and u.max() <= 1 + 1e-9
    # Kolmogorov-Smirnov against U(0, 1): a fixed or halved jitter fails it.
    assert stats.kstest(u, "uniform").pvalue > 1e-3


def test_a_frame_of_another_node_is_not_delayed(wire):
    arb = Arbiter(BusParams(faults=(BusFault(kind="delay", node=1, delay_s=1e-3, jitter_s=1e-3),)))
    arb.passthrough = False
    bus = ModeledBus(wire, arb, False)
    bus.send(frame(0x182))
    (rec,) = arb.flush()
    assert rec.fate == "ok" and rec.t_start == 0.0


@settings(max_examples=40, deadline=None)
@given(size=st.integers(1, 40), extra=st.integers(1, 5))
def test_a_senders_queue_holds_exactly_tx_queue_frames(size, extra):
    with can.Bus(interface="virtual", channel="bq-h") as inner:
        arb = Arbiter(BusParams(tx_queue_frames=size))
        arb.passthrough = False
        drive = ModeledBus(inner, arb, False)
        for _ in range(size + extra):
            drive.send(frame(0x181))
        # Another node's queue is its own: the controller's frame still fits.
        master = ModeledBus(inner, arb, True)
        master.send(frame(0x201))
        assert arb.counts.get("overrun", 0) == extra
        recs = arb.flush()
        assert sum(r.cob_id == 0x181 for r in recs) == size
        assert sum(r.cob_id == 0x201 for r in recs) == 1
        # Emptied by the flush: a full queue's worth fits again, one more does not.
        for _ in range(size + 1):
            drive.send(frame(0x181))
        assert arb.counts["overrun"] == extra + 1
        drive.shutdown()
        master.shutdown()
