"""The policy protocol (faster.FlowPolicy): a policy of the test's own, neither this project's VLA
nor LeRobot's, built only from the documented pieces, streamed, batched and served, and the
server's word on what it does not run, on a model that fails and on a device it does not have."""

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

pytest.importorskip("torch")
import torch

import faster
from faster.errors import InvalidArgumentError, ProtocolError, ServerError
from faster.serving.protocol import packb
from faster.serving.server import PolicyServer, ServerConfig
from faster.serving.ws_client import PolicyClient, wire_request

H, A, S = 8, 3, 4

# A user's small flow model and its factory: what docs/guide.md shows.
USER_MODULE = textwrap.dedent(
    """
    import torch
    import faster

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            torch.manual_seed(0)
            self.backbone = torch.nn.Linear(4, 16)
            self.expert = torch.nn.Sequential(torch.nn.Linear(16 + 3 + 16, 32), torch.nn.Tanh(), torch.nn.Linear(32, 3))

        def encode(self, obs):  # {"state": [B, 4]} -> [B, 16]
            return torch.tanh(self.backbone(obs["state"]))

        def velocity(self, cache, x, tau):  # x [B, H, 3], tau [B, H] -> [B, H, 3]
            b, h, _ = x.shape
            freqs = torch.arange(1, 9, dtype=x.dtype)
            t = torch.cat([torch.sin(tau[..., None] * freqs), torch.cos(tau[..., None] * freqs)], -1)
            return self.expert(torch.cat([cache[:, None].expand(b, h, 16), x, t], -1))

    SPEC = {"state": {"shape": [4], "dtype": "float32", "required": True},
            "prompt": {"shape": [], "dtype": "str", "required": False}}

    def make(velocity=None):
        net = Net()
        return faster.FlowPolicy(net.encode, velocity or net.velocity, horizon=8, action_dim=3, observation_spec=SPEC,
                                 module=net, mix_p=0.5, max_delay=3, schedules=("has", "constant"), name="toy")

    def broken():  # a model whose velocity has the wrong shape
        net = Net()
        return make(velocity=lambda cache, x, tau: net.velocity(cache, x, tau)[..., :2])
    """
)


@pytest.fixture(scope="module")
def user_module(tmp_path_factory):
    root = tmp_path_factory.mktemp("user")
    (root / "toy_policy.py").write_text(USER_MODULE)
    sys.path.insert(0, str(root))
    import toy_policy

    yield root, toy_policy
    sys.path.remove(str(root))


def _obs(seed=0):
    return {"state": np.random.default_rng(seed).standard_normal(S).astype(np.float32), "prompt": "go"}


def test_a_flow_policy_streams_has_with_prefix_and_early_stop(user_module):
    _, toy = user_module
    policy = toy.make()
    assert policy.default_schedule == "has" and policy.max_trained_delay == 3
    prefix = np.full((2, A), 0.1, np.float32)
    stream = policy.stream(_obs(), delay=2, prefix=prefix, horizon=3, seed=1)
    first = stream.step()
    assert [e.index for e in first] == [2] and stream.report.nfe == 1  # the first action after one step
    events = first + stream.run()
    assert [e.index for e in events] == [2, 3, 4] and stream.report.early_stopped
    # the same actions as the whole HAS chunk of the same noise (early stop cuts, never changes)
    whole = policy.infer(_obs(), delay=2, prefix=prefix, seed=1)
    np.testing.assert_allclose(np.stack([e.action for e in events]), whole[2:5], atol=1e-6)
    np.testing.assert_allclose(whole[:2], prefix)


def test_a_flow_policy_checks_its_observations_by_its_spec(user_module):
    _, toy = user_module
    policy = toy.make()
    with pytest.raises(InvalidArgumentError, match="missing \\['state'\\]"):
        policy.stream({"prompt": "go"})
    with pytest.raises(InvalidArgumentError, match="unknown fields \\['images'\\]"):
        policy.stream({**_obs(), "images": np.zeros((1, 8, 8, 3), np.uint8)})
    with pytest.raises(faster.ShapeError, match="state"):
        policy.stream({"state": np.zeros(5, np.float32)})
    with pytest.raises(faster.NonFiniteError, match="state"):
        policy.stream({"state": np.full(S, np.nan, np.float32)})
    with pytest.raises(InvalidArgumentError, match="dtype must be one of"):
        faster.FlowPolicy(
            lambda b: b, lambda c, x, t: x, horizon=8, action_dim=3, observation_spec={"s": {"dtype": "x"}}
        )


def test_the_batch_engine_batches_a_flow_policy_as_it_runs_alone(user_module):
    from faster.runtime.batching import BatchEngine
    from test_batching import _alone, _assert_same, _drain

    _, toy = user_module
    policy = toy.make()
    requests = [
        dict(observation=_obs(k), request_id=k, schedule=s, streamed=True, delay=d, horizon=h, seed=k,
             prefix=np.full((d, A), 0.1 * k, np.float32) if d else None)
        for k, (s, d, h) in enumerate([("has", 2, 3), ("constant", 1, None), ("has", 0, None)])
    ]  # fmt: skip
    alone = [_alone(policy, r) for r in requests]
    produced, errors, batch = _drain(BatchEngine(max_batch=3), [(0, r["request_id"], policy, r) for r in requests])
    assert not errors and [batch[k] for k in range(3)] == [3, 3, 3]
    for r, a in zip(requests, alone, strict=True):
        _assert_same(a, produced[r["request_id"]])


def test_faster_serve_serves_a_policy_factory_and_refuses_what_the_policy_does_not_run(user_module):
    from faster.studies.demo import ServerProcess

    root, toy = user_module
    env = {"PYTHONPATH": str(root)}
    with ServerProcess(None, extra=["--policy-factory", "toy_policy:make"], env=env) as srv:
        assert srv.info["model"] == "make" and srv.info["checkpoint"] == "toy_policy:make"
        with PolicyClient(srv.uri) as c:
            m = c.metadata
            assert m["schedules"] == ["has", "constant"] and m["horizon"] == H and m["action_dim"] == A
            assert set(m["observation_spec"]) == {"state", "prompt", "time"}
            prefix = np.full((2, A), 0.1, np.float32)
            got = list(c.stream(_obs(), delay=2, prefix=prefix, horizon=3, seed=7))
            # refused by the client before sending, with the server's code (its checks, the policy's metadata)
            with pytest.raises(ProtocolError, match="does not run schedule 'rtc'") as err:
                c.infer(_obs(), schedule="rtc", delay=2, prefix=np.zeros((3, A), np.float32))
            assert err.value.code == "bad_argument"
            with pytest.raises(ProtocolError) as err:
                c.infer({"state": np.zeros(S, np.float32), "images": np.zeros((1, 8, 8, 3), np.uint8)})
            assert err.value.code == "unknown_field"
            with pytest.raises(ProtocolError) as err:
                c.infer({"prompt": "go"})
            assert err.value.code == "missing_field"
            # and by the server, sent as they are
            assert c.send_raw(packb(wire_request(_obs(), 5, schedule="rtc")))["error"]["code"] == "bad_argument"
            unknown = wire_request({**_obs(), "images": np.zeros((1, 8, 8, 3), np.uint8)}, 6)
            assert c.send_raw(packb(unknown))["error"]["code"] == "unknown_field"
    want = toy.make().stream(_obs(), delay=2, prefix=prefix, horizon=3, seed=7).run()
    assert [i for i, _, _ in got] == [e.index for e in want] == [2, 3, 4]
    np.testing.assert_allclose(np.stack([a for _, a, _ in got]), np.stack([e.action for e in want]), atol=1e-5)


def test_a_model_fault_is_internal_and_names_the_model_and_the_server_serves_on(user_module):
    _, toy = user_module
    with PolicyServer({"toy": toy.broken(), "ok": toy.make()}, ServerConfig(port=0)) as srv, PolicyClient(srv.uri) as c:
        with pytest.raises(ServerError, match="the model 'toy' failed") as err:
            c.infer(_obs(), seed=1)
        assert err.value.code == "internal" and "shape" in str(err.value)
        assert c.infer(_obs(), seed=1, policy="ok")["valid"] == H  # the connection and the server go on


def test_bad_factories_and_devices_are_clear_errors(user_module):
    from faster.serving.server import checked_device, policy_from_factory

    root, _ = user_module
    bad = {
        "toy_policy": "MODULE:FUNCTION",
        "no_such_mod:make": "cannot import",
        "toy_policy:nothing": "no function 'nothing'",
        "toy_policy:SPEC": "no function 'SPEC'",  # not callable
    }
    for spec, words in bad.items():
        with pytest.raises(InvalidArgumentError, match=words):
            policy_from_factory(spec)
    assert checked_device("cpu") == "cpu"
    if not torch.cuda.is_available():
        with pytest.raises(InvalidArgumentError, match="no CUDA device"):
            checked_device("cuda")
    with pytest.raises(InvalidArgumentError, match="not a torch device"):
        checked_device("gpu0")
    run = subprocess.run(
        [sys.executable, "-m", "faster", "serve", "--port", "0", "--policy-factory", "toy_policy:make",
         "--device", "cuda:7"],
        capture_output=True, text=True, timeout=120, env={"PYTHONPATH": str(root), "PATH": ""},
    )  # fmt: skip
    assert run.returncode != 0 and "--device cuda:7" in run.stderr and "Traceback" not in run.stderr


def test_a_lerobot_policy_is_served_and_streams_what_it_streams_in_process(tmp_path):
    pytest.importorskip("lerobot")
    from faster.integrations.lerobot import tiny, wrap

    policy = wrap(tiny.tiny_smolvla(tiny.write_tiny_smolvlm(tmp_path / "vlm"), action_dim=7))
    batch = {k: v.numpy() for k, v in tiny.example_batch(policy.lerobot, seed=3).items()}
    prefix = np.zeros((2, 7), np.float32)
    with PolicyServer(policy, ServerConfig(port=0)) as srv, PolicyClient(srv.uri) as c:
        assert c.metadata["observation_spec"]["observation.language.tokens"]["dtype"] == "int64"
        assert c.metadata["schedule"] == "constant"  # a stock policy, never trained on HAS times
        got = list(c.stream(batch, delay=2, prefix=prefix, horizon=4, seed=9, schedule="has"))
        missing = {k: v for k, v in batch.items() if k != "observation.state"}
        with pytest.raises(ProtocolError) as err:  # the client checks the policy's spec before sending
            c.infer(missing)
        assert err.value.code == "missing_field" and "observation.state" in str(err.value)
        assert c.send_raw(packb(wire_request(missing, 1)))["error"]["code"] == "missing_field"  # as the server
    want = policy.stream(batch, delay=2, prefix=prefix, horizon=4, seed=9, schedule="has").run()
    assert [i for i, _, _ in got] == [e.index for e in want] == [2, 3, 4, 5]
    np.testing.assert_allclose(np.stack([a for _, a, _ in got]), np.stack([e.action for e in want]), atol=1e-5)
    assert json.dumps(srv.stats.as_dict())  # the server counted it as any other
