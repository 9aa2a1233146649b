"""The closed loop at run time: what the robot side does while a policy infers.

- :mod:`~faster.runtime.messages`: :class:`Request` and :class:`Delivery`, what a client and
  its inference backend exchange
- :mod:`~faster.runtime.modes`: the registry of execution modes (sync, async, rtc, ttrtc, faster),
  one entry of attributes each
- :mod:`~faster.runtime.client`: the robot client (the fixed-rate control loop and its action buffer)
- :mod:`~faster.runtime.delay`: the delay d estimated from counted control steps
- :mod:`~faster.runtime.inference`: how each mode (sync, async, rtc, ttrtc, faster) runs the policy
- :mod:`~faster.runtime.batching`: continuous batching, many requests in one backbone pass and one
  expert pass per Euler step (the server's)
- :mod:`~faster.runtime.affinity`: CPU pinning, the server and the control loop on CPUs of their own
- :mod:`~faster.runtime.latency`: latency profiles (when each action of an inference is available)
- :mod:`~faster.runtime.virtual_clock`, :mod:`~faster.runtime.wall_clock`: inference backends
- :mod:`~faster.runtime.analysis`: the paper's reaction model (Tables 1-3)
- :mod:`~faster.runtime.plan`: d and s of a mode by the paper's rules
"""
