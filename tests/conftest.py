"""Shared fixtures: the tiny policy, the scripted robot-side backend and its tick loop, bounded waits.

A quick run leaves out the end-to-end tests: ``pytest -m "not slow"`` (``make test`` runs them all)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede any mujoco import
os.environ["HF_HUB_OFFLINE"] = "1"  # no test may reach the Hugging Face Hub (lerobot, transformers)

import time

import numpy as np
import pytest

from faster.runtime.messages import Delivery

DT = 1.0 / 30.0  # the control period of the scripted backend's requests


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


# ------------------------------------------------------------------------------ the tiny policy
def _fingerprint(policy) -> tuple:
    """What a test could change on a shared policy: its weights and the attributes it acts on."""
    return (
        {k: v.detach().clone() for k, v in policy.model.state_dict().items()},
        (policy.rtc_beta, policy.max_trained_delay, policy.default_schedule, str(policy.device)),
    )


@pytest.fixture(scope="session")
def tiny_policy():
    """``tiny_policy(**config_overrides)``: the untrained policy of the ``tiny`` preset
    (``load_policy(preset="tiny", ...)``, seeded: the same weights on every call). One instance
    per set of overrides serves the whole session, so a test must not change it: the session
    fails at its end if one did. ``tiny_policy(fresh=True, ...)``: a new instance of its own,
    to change at will."""
    pytest.importorskip("torch")
    from faster.policy import load_policy

    shared: dict[tuple, tuple] = {}

    def make(fresh: bool = False, **overrides):
        if fresh:
            return load_policy(preset="tiny", **overrides)
        key = tuple(sorted(overrides.items()))
        if key not in shared:
            policy = load_policy(preset="tiny", **overrides)
            shared[key] = (policy, _fingerprint(policy))
        return shared[key][0]

    yield make
    import torch

    for key, (policy, (weights, attrs)) in shared.items():
        now_weights, now_attrs = _fingerprint(policy)
        changed = [k for k, v in weights.items() if not torch.equal(v, now_weights[k])]
        assert not changed and attrs == now_attrs, (
            f"a test changed the shared tiny policy {dict(key)} ({changed[:3]}, {attrs} -> {now_attrs}): "
            "ask tiny_policy(fresh=True) for one of its own"
        )


@pytest.fixture(scope="session")
def tiny(tiny_policy):
    """The tiny policy with the preset's own shapes (H = 8)."""
    return tiny_policy()


@pytest.fixture(scope="session")
def tiny_sim(tiny_policy):
    """The tiny policy shaped for the MuJoCo arm (its state and action dims), H = 16."""
    pytest.importorskip("mujoco")
    import faster.sim as sim

    return tiny_policy(state_dim=sim.STATE_DIM, action_dim=sim.ACTION_DIM, horizon=16)


# ---------------------------------------------------------------- a backend of known timing
class ScriptedBackend:
    """A robot-side inference backend whose timing is known exactly: chunk index i of request r
    is the action [100 * r.step + i, r.id]; each index becomes available ``latency + n *
    per_index`` after the request (n counts from index ``r.delay``; ``per_index`` None: the whole
    chunk at once, ``latency`` after it)."""

    def __init__(self, latency: float, horizon: int = 12, per_index: float | None = None):
        self.latency, self.horizon, self.per_index = latency, horizon, per_index
        self.pending: list[tuple[float, Delivery]] = []
        self.busy_until = -1.0
        self.requests = []

    def submit(self, request):
        self.requests.append(request)
        chunk = np.array([[100 * request.step + i, request.id] for i in range(self.horizon)], np.float32)
        t0 = request.step * DT
        if self.per_index is None:
            self.pending.append((t0 + self.latency, Delivery(request.id, np.arange(self.horizon), chunk, True)))
            self.busy_until = t0 + self.latency
        else:
            idx = list(range(request.delay, self.horizon))
            for n, i in enumerate(idx):
                t = t0 + self.latency + n * self.per_index
                self.pending.append((t, Delivery(request.id, np.array([i]), chunk[i : i + 1], n == len(idx) - 1)))
            self.busy_until = t0 + self.latency + (len(idx) - 1) * self.per_index

    def poll(self, now):
        ready = [d for t, d in self.pending if t <= now + 1e-12]
        self.pending = [(t, d) for t, d in self.pending if t > now + 1e-12]
        return ready

    def busy(self, now):
        return now < self.busy_until - 1e-12


@pytest.fixture
def scripted_backend():
    """The class :class:`ScriptedBackend`: ``scripted_backend(latency, horizon=12, per_index=None)``."""
    return ScriptedBackend


def _run_ticks(client, ticks: int) -> list:
    """Ticks 0 .. ticks - 1 at the control period (holding [-1, -1] on a stall); per tick, the
    executed action's first entry (100 * request step + chunk index) or None."""
    out = []
    for k in range(ticks):
        r = client.tick(k, {"time": k * DT}, hold=np.full(2, -1.0, np.float32))
        out.append(None if r.action is None else int(r.action[0]))
    return out


@pytest.fixture
def run_ticks():
    """``run_ticks(client, ticks)``: drives a robot client over a 2-dim scripted backend."""
    return _run_ticks


# ------------------------------------------------------------------------------ bounded waits
def _wait_until(predicate, timeout: float = 10.0, what: str = "the condition", interval: float = 0.005):
    """Polls ``predicate()`` every ``interval`` s until it is true (and returns its value); fails
    the test naming ``what`` if it is still false after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            pytest.fail(f"timed out after {timeout} s waiting for {what}")
        time.sleep(interval)


@pytest.fixture
def wait_until():
    """``wait_until(predicate, timeout=10.0, what="...")``: a bounded wait (see :func:`_wait_until`)."""
    return _wait_until
