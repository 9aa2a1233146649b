"""The online delay estimate from counted control steps (faster.runtime.delay)."""

import numpy as np
import pytest

from faster.errors import InvalidArgumentError
from faster.runtime.delay import DelayEstimator, DelayEstimatorConfig, delay_sample


def test_a_sample_is_the_smallest_delay_that_puts_every_action_on_time():
    assert delay_sample([3, 3, 3, 3]) == 3  # a whole chunk: its arrival
    assert delay_sample([2, 2, 3, 5]) == 2  # streamed, each in time for its own step
    assert delay_sample([2, 4, 4, 4]) == 3  # index d + 1 came two steps after d: one more step of delay
    assert delay_sample([0, 0]) == 0
    for arrivals in ([1, 5, 2], [4, 4, 9, 9], [0, 3, 3, 3, 7]):
        d = delay_sample(arrivals)
        assert all(a <= d + j for j, a in enumerate(arrivals))  # on time with d ...
        assert any(a > d - 1 + j for j, a in enumerate(arrivals))  # ... and not with d - 1
    with pytest.raises(InvalidArgumentError):
        delay_sample([])


def test_the_estimate_leaves_out_the_warm_up_and_takes_a_windowed_percentile():
    est = DelayEstimator(4, DelayEstimatorConfig(window=5, percentile=80, warmup=2, max_delay=9))
    assert est.delay == 4  # nothing measured yet
    est.add([12, 12])  # the slow first calls
    est.add([11, 11])
    assert est.delay == 4 and est.samples == []
    for a in ([2], [3], [2], [2], [3]):
        est.add(a)
    assert est.samples == [2, 3, 2, 2, 3] and est.delay == 3
    for _ in range(5):  # the window forgets
        est.add([2])
    assert est.delay == 2
    for _ in range(5):
        est.add([20])
    assert est.delay == 9  # capped: the chunk must still hold s actions after the prefix


def test_the_robot_client_adapts_its_delay_from_counted_steps():
    from faster.runtime.client import ClientConfig, RobotClient
    from faster.runtime.messages import Delivery

    class Late:  # every chunk arrives 3 ticks after its request
        def __init__(self):
            self.waiting = []

        def submit(self, request):
            self.waiting.append((request.step + 3, request))

        def poll(self, now):
            k = round(now * 30)
            out = [
                Delivery(r.id, np.arange(8), np.full((8, 2), r.id, np.float32), done=True)
                for t, r in self.waiting
                if t <= k
            ]
            self.waiting = [(t, r) for t, r in self.waiting if t > k]
            return out

        def busy(self, now):
            return False

    cfg = ClientConfig(
        "ttrtc",
        delay=1,
        execution_horizon=4,
        action_dim=2,
        adapt_delay=DelayEstimatorConfig(window=4, warmup=1, max_delay=4),
    )
    client = RobotClient(cfg, Late())
    delays = []
    for k in range(60):
        r = client.tick(k, {"time": k / 30}, hold=np.zeros(2, np.float32))
        if r.triggered is not None:
            delays.append(r.triggered.delay)
    assert delays[0] == 1 and delays[-1] == 3  # from the configured d to the counted one
    assert client.stall_fraction == 0.0  # with d = 3 every chunk is in time
    with pytest.raises(InvalidArgumentError):
        ClientConfig("sync", 0, 4, 2, adapt_delay=DelayEstimatorConfig())
    with pytest.raises(InvalidArgumentError, match="max_delay"):  # uncapped, d could outgrow the chunk
        RobotClient(ClientConfig("ttrtc", 1, 4, 2, adapt_delay=DelayEstimatorConfig()), Late())
    backend = Late()
    backend.horizon = 10  # a backend that knows H (the websocket one reads it from the metadata)
    client = RobotClient(ClientConfig("ttrtc", 1, 4, 2, adapt_delay=DelayEstimatorConfig()), backend)
    assert client.estimator.config.max_delay == 6
