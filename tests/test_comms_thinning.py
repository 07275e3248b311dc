"""Thinned subscriptions (comms.session.Thinner): per key at most about one message per
interval delivered, every payload still decoded (a bad one dropped and counted, and it
never takes a key's turn); a real zenoh pair for the subscription itself."""

from __future__ import annotations

import asyncio
import time

import pytest

from comms.codec import encode
from comms.keys import KeyKind
from comms.messages import UavState
from comms.session import THIN_MAX_KEYS, THIN_TOLERANCE, Received, Thinner
from tests.test_comms_codec import state
from tests.test_comms_zenoh import eventually, run, swarm


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_thinner_takes_one_per_interval_per_key_with_jitter() -> None:
    clock = FakeClock()
    thin = Thinner(0.2, clock)
    taken = []
    for k in range(20):  # 10 Hz, +-10 ms of jitter, two keys
        clock.t = 100.0 + 0.1 * k + (0.01 if k % 3 == 0 else -0.01)
        for key in ("a", "b"):
            if thin.due(key):
                thin.taken(key)
                taken.append((key, k))
    a = [k for key, k in taken if key == "a"]
    assert a == [k for key, k in taken if key == "b"]  # keys are independent
    assert len(a) == 10 and a == list(range(0, 20, 2))  # one in two: 5 Hz of 10 Hz
    assert thin.skipped == 20


def test_thinner_slot_is_taken_only_by_a_delivered_message() -> None:
    clock = FakeClock()
    thin = Thinner(1.0, clock)
    assert thin.due("k")  # a refused payload: due, but never `taken`
    clock.t += 0.01
    assert thin.due("k")  # so the next one is decoded at once
    thin.taken("k")
    clock.t += THIN_TOLERANCE * 1.0 - 0.01
    assert not thin.due("k")
    clock.t += 0.02
    assert thin.due("k")


def test_thinner_forgets_keys_past_its_cap_and_refuses_bad_intervals() -> None:
    clock = FakeClock()
    thin = Thinner(1.0, clock)
    for i in range(THIN_MAX_KEYS + 5):
        thin.taken(f"k{i}")
    assert len(thin._last) <= THIN_MAX_KEYS
    for bad in (0.0, -1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError):
            Thinner(bad)


@pytest.mark.integration
def test_thinned_subscription_over_zenoh_delivers_fewer_and_still_counts_bad_ones() -> None:
    async def body() -> None:
        async with swarm(2) as (hub, agent):
            got: list[Received] = []
            all_got: list[Received] = []
            pattern = agent.keys.all_uavs(KeyKind.UAV_STATE)
            agent.subscribe(pattern, got.append, min_interval_s=0.2)
            agent.subscribe(pattern, all_got.append)  # unthinned: every message
            assert await hub.wait_for_subscribers(hub.keys.for_message(state("uav2")))
            decoded_before = agent.decoder.decoded
            key = hub.keys.for_message(state("uav2"))
            hub.put_raw(key, b"{nope")  # refused: counted, and takes no turn
            await eventually(lambda: agent.decoder.dropped >= 2)
            dropped_before = agent.decoder.dropped
            for k in range(20):  # 10 Hz for 2 s, two UAVs
                for uav in ("uav2", "uav3"):
                    hub.publish(state(uav, stamp_ns=1_700_000_000_000_000_000 + k))
                if k == 1:  # a bad payload right after a delivered one: still counted
                    hub.put_raw(key, encode(state("uav2")).replace(b'"stamp_ns":', b'"x":1,'
                                                                   b'"stamp_ns":'))
                await asyncio.sleep(0.1)
            await eventually(lambda: len(all_got) == 40)
            await asyncio.sleep(0.2)
            for uav in ("uav2", "uav3"):
                mine = [r.message for r in got
                        if isinstance(r.message, UavState) and r.message.uav_id == uav]
                assert mine and mine[0].stamp_ns == 1_700_000_000_000_000_000
                assert 7 <= len(mine) <= 13, len(mine)  # about 5 Hz of 10 Hz
            assert agent.thinned == 40 - len(got)
            # every payload went through the decoder, on both subscriptions; the bad one
            # was dropped and counted by each
            assert agent.decoder.decoded - decoded_before == 2 * 40
            assert agent.decoder.dropped - dropped_before == 2

    t0 = time.monotonic()
    run(body)
    assert time.monotonic() - t0 < 15
