"""The torch policy: model shapes, the read-only cache, per-token time, checkpoints, the policy
wrapper (stream / infer / RTC) and its input validation."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import faster  # noqa: E402
from faster.errors import (  # noqa: E402
    CheckpointError,
    DTypeError,
    FasterError,
    InvalidArgumentError,
    NonFiniteError,
    ShapeError,
)
from faster.policy import default_checkpoint_path, load_policy  # noqa: E402
from faster.policy.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from faster.policy.config import PRESETS, PolicyConfig, policy_config  # noqa: E402
from faster.policy.model import PolicyNet  # noqa: E402
from faster.policy.rtc import guidance_weight, prefix_weights  # noqa: E402


def randomize_modulation(net: PolicyNet, seed: int = 0) -> PolicyNet:
    """adaLN-Zero starts with zero modulation, which hides tau; give it random weights."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        net.modulation.weight.copy_(torch.randn(net.modulation.weight.shape, generator=g) * 0.2)
        net.modulation.bias.copy_(torch.randn(net.modulation.bias.shape, generator=g) * 0.2)
    return net


@pytest.fixture(scope="module")
def tiny(tiny_policy):
    """Here (overriding conftest's) the tiny policy with random modulation: an instance of its own."""
    policy = tiny_policy(fresh=True)
    randomize_modulation(policy.model)
    return policy


def batch_inputs(cfg: PolicyConfig, b: int = 2, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    images = torch.randint(
        0, 256, (b, cfg.num_cameras, cfg.image_size, cfg.image_size, 3), generator=g, dtype=torch.uint8
    )
    tokens = torch.randint(0, 257, (b, cfg.max_prompt_tokens), generator=g)
    state = torch.randn(b, cfg.state_dim, generator=g)
    x = torch.randn(b, cfg.horizon, cfg.action_dim, generator=g)
    tau = torch.rand(b, cfg.horizon, generator=g)
    return images, tokens, state, x, tau


@pytest.mark.parametrize("preset", list(PRESETS))
def test_every_preset_builds_and_maps_shapes(preset):
    cfg = policy_config(preset, num_cameras=2)
    net = PolicyNet(cfg).eval()
    images, tokens, state, x, tau = batch_inputs(cfg)
    with torch.no_grad():
        cache = net.encode(images, tokens, state)
        v = net.velocity(cache, x, tau)
    assert v.shape == x.shape and torch.isfinite(v).all()
    counts = net.num_parameters()
    assert counts["total"] == sum(p.numel() for p in net.parameters())
    if cfg.architecture == "cached":
        assert len(cache.kv) == cfg.expert_depth
        assert cache.kv[0][0].shape == (2, cfg.num_heads, cfg.prefix_tokens, cfg.head_dim)
    else:
        assert cache.tokens.shape == (2, cfg.prefix_tokens, cfg.width)


@pytest.mark.parametrize("preset", ["tiny", "ae-heavy"])
def test_expert_steps_read_the_cache_and_never_write_it(preset):
    cfg = policy_config(preset)
    net = randomize_modulation(PolicyNet(cfg).eval())
    images, tokens, state, x, tau = batch_inputs(cfg)
    with torch.no_grad():
        cache = net.encode(images, tokens, state)
        before = [t.clone() for kv in cache.kv for t in kv]
        before += [cache.tokens.clone()] if cache.tokens is not None else []
        v1 = net.velocity(cache, x, tau)
        for _ in range(3):
            net.velocity(cache, torch.randn_like(x), torch.rand_like(tau))
        v2 = net.velocity(cache, x, tau)
        after = [t for kv in cache.kv for t in kv] + ([cache.tokens] if cache.tokens is not None else [])
        fresh = net.velocity(net.encode(images, tokens, state), x, tau)
    for a, b in zip(before, after):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    torch.testing.assert_close(v1, v2, rtol=0, atol=0)
    torch.testing.assert_close(v1, fresh)


def test_flow_time_enters_per_token():
    cfg = policy_config("tiny")
    net = randomize_modulation(PolicyNet(cfg).eval())
    images, tokens, state, x, tau = batch_inputs(cfg, b=1)
    with torch.no_grad():
        cache = net.encode(images, tokens, state)
        v = net.velocity(cache, x, tau)
        tau2 = tau.clone()
        tau2[0, 3] = 1.0 - tau2[0, 3]
        v2 = net.velocity(cache, x, tau2)
    changed = (v - v2).abs().amax(-1)[0]
    assert changed[3] > 1e-3  # the token whose time changed moves most
    assert int(changed.argmax()) == 3


@pytest.mark.parametrize("preset", ["tiny", "ae-heavy"])
def test_the_state_reaches_every_action_token_directly(preset):
    """pi0-style: besides its prefix token, the state is added to each expert token's input."""
    cfg = policy_config(preset)
    net = randomize_modulation(PolicyNet(cfg).eval())
    images, tokens, state, x, tau = batch_inputs(cfg, b=1)
    with torch.no_grad():
        cache = net.encode(images, tokens, state)
        assert cache.state.shape == (1, cfg.expert_width)
        other = net.encode(images, tokens, state + 1.0)
        # only the direct path differs: same kv / tokens, the other state's embedding
        mixed = type(cache)(batch=1, kv=cache.kv, tokens=cache.tokens, state=other.state)
        v, v_mixed = net.velocity(cache, x, tau), net.velocity(mixed, x, tau)
    assert (v - v_mixed).abs().amax(-1).min() > 1e-4  # every token moves


def test_batch_one_cache_broadcasts():
    cfg = policy_config("tiny")
    net = randomize_modulation(PolicyNet(cfg).eval())
    images, tokens, state, x, tau = batch_inputs(cfg, b=1)
    with torch.no_grad():
        cache = net.encode(images, tokens, state)
        xb, taub = x.expand(3, -1, -1), tau.expand(3, -1)
        vb = net.velocity(cache, xb, taub)
        v = net.velocity(cache, x, tau)
    torch.testing.assert_close(vb, v.expand(3, -1, -1), rtol=1e-5, atol=1e-6)


def test_config_validation_and_json_round_trip():
    cfg = policy_config("default", state_dim=9, action_dim=7)
    assert PolicyConfig.from_dict(json.loads(cfg.to_json())) == cfg
    with pytest.raises(InvalidArgumentError, match="unknown preset"):
        policy_config("huge")
    with pytest.raises(InvalidArgumentError, match="unknown fields"):
        PolicyConfig.from_dict({**cfg.to_dict(), "colour": 1})
    with pytest.raises(InvalidArgumentError, match="image_size"):
        policy_config("tiny", image_size=60)
    with pytest.raises(InvalidArgumentError, match="expert_kv_layers"):
        policy_config("tiny", expert_kv_layers=(0, 5))
    with pytest.raises(InvalidArgumentError, match="time_embed_dim"):
        policy_config("tiny", time_embed_dim=33)
    with pytest.raises(InvalidArgumentError, match="width"):
        policy_config("tiny", width=10**6)
    with pytest.raises(InvalidArgumentError, match="mlp_ratio"):
        policy_config("tiny", mlp_ratio=float("inf"))


# ----------------------------------------------------------------------------- checkpoints
def test_checkpoint_round_trip_gives_the_same_actions(tmp_path, tiny):
    save_checkpoint(tmp_path / "ck", tiny.model, meta={"note": "test"})
    loaded = load_policy(tmp_path / "ck")
    assert loaded.meta == {"note": "test"} and loaded.config == tiny.config
    obs = tiny.example_observation()
    noise = torch.randn(tiny.config.horizon, tiny.config.action_dim)
    np.testing.assert_array_equal(tiny.infer(obs, noise=noise), loaded.infer(obs, noise=noise))


def test_checkpoint_errors_name_what_is_wrong(tmp_path, tiny):
    with pytest.raises(CheckpointError, match="not a directory"):
        load_checkpoint(tmp_path / "nothing")
    ck = save_checkpoint(tmp_path / "ck", tiny.model)
    doc = json.loads((ck / "config.json").read_text())
    doc["policy"]["width"] = 96  # the weights no longer fit the config
    (ck / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match=r"has shape .* the config expects"):
        load_checkpoint(ck)
    doc["policy"]["colour"] = "red"
    (ck / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="colour"):
        load_checkpoint(ck)
    (ck / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_checkpoint(ck)
    ck2 = save_checkpoint(tmp_path / "ck2", tiny.model)
    (ck2 / "model.safetensors").write_bytes(b"\x00" * 20)
    with pytest.raises(CheckpointError, match="safetensors"):
        load_checkpoint(ck2)
    save_checkpoint(
        tmp_path / "ck4",
        tiny.model,
        state_dict={k: v for k, v in tiny.model.state_dict().items() if not k.startswith("action_out")},
    )
    with pytest.raises(CheckpointError, match="missing tensors"):
        load_checkpoint(tmp_path / "ck4")
    zero_std = {**tiny.model.state_dict(), "action_std": torch.zeros(tiny.config.action_dim)}
    save_checkpoint(tmp_path / "ck5", tiny.model, state_dict=zero_std)
    with pytest.raises(CheckpointError, match="action_std"):
        load_checkpoint(tmp_path / "ck5")


def test_default_checkpoint_or_a_clear_error():
    if (default_checkpoint_path() / "config.json").is_file():
        assert isinstance(load_policy(), faster.Policy)
    else:
        with pytest.raises(CheckpointError, match="no default checkpoint"):
            load_policy()
    with pytest.raises(InvalidArgumentError):
        load_policy("x", preset="tiny")


# ---------------------------------------------------------------------------------- policy
@pytest.mark.parametrize("schedule", ["has", "constant"])
def test_policy_stream_yields_final_actions_in_robot_units(tiny, schedule):
    cfg = tiny.config
    obs = tiny.example_observation()
    d, s = 2, 3
    prefix = np.arange(d * cfg.action_dim, dtype=np.float32).reshape(d, cfg.action_dim)
    noise = torch.randn(cfg.horizon, cfg.action_dim)
    stream = tiny.stream(obs, delay=d, prefix=prefix, horizon=s, schedule=schedule, noise=noise)
    events = list(stream)
    sched = tiny.schedule(schedule)
    stop = sched.steps_to_finalize(d, s)
    finalize = sched.finalize_steps(d)
    assert [e.index for e in events] == [i for i in range(d, cfg.horizon) if finalize[i] <= stop]
    assert stream.report.nfe == stop and stream.report.encode_time > 0
    assert stream.report.ttfa >= stream.report.encode_time
    chunk = stream.chunk()
    np.testing.assert_allclose(chunk[:d], prefix, rtol=1e-6, atol=1e-5)  # robot units, through normalization
    for e in events:
        assert e.action.shape == (cfg.action_dim,) and e.action.dtype == np.float32
        np.testing.assert_array_equal(e.action, chunk[e.index])


def test_policy_stream_matches_a_bare_sampler_on_the_model(tiny):
    cfg = tiny.config
    obs = tiny.example_observation(seed=3)
    noise = torch.randn(cfg.horizon, cfg.action_dim)
    chunk = tiny.infer(obs, noise=noise)
    cache = tiny.encode(obs)
    bare = faster.StreamingSampler(tiny.velocity_fn(cache), tiny.schedule("has")).stream(noise)
    bare.run()
    raw = bare.chunk()
    expect = raw * tiny.model.action_std.numpy() + tiny.model.action_mean.numpy()
    np.testing.assert_allclose(chunk, expect, rtol=1e-5, atol=1e-6)


def test_rtc_weights_and_guidance():
    w = prefix_weights(3, 4, 12)
    assert (w[:3] == 1).all() and (w[8:] == 0).all()
    assert (np.diff(w[2:9]) <= 0).all() and 0 < w[3] < 1
    assert guidance_weight(1.0) == 5.0 and guidance_weight(0.0) == 0.0
    assert 0 < guidance_weight(0.3) <= 5.0


@pytest.mark.parametrize("inference_mode", [False, True])
def test_stop_gradient_rtc_equals_the_vjp_version_when_the_jacobian_is_the_identity(inference_mode):
    from faster.policy.rtc import RTCSampler

    h, dim, d, s = 12, 3, 2, 4
    gen = torch.Generator().manual_seed(3)
    drift = torch.randn(h, dim, generator=gen)
    mix = torch.randn(dim, dim, generator=gen)
    noise = torch.randn(h, dim, generator=gen)
    prefix = torch.randn(h - s, dim, generator=gen)
    schedule = faster.ConstantSchedule(h, 5)

    def chunk(velocity, stop_gradient):
        sampler = RTCSampler(velocity, schedule, stop_gradient=stop_gradient)
        with torch.inference_mode(inference_mode):
            stream = sampler.stream(noise.clone(), delay=d, prefix=prefix, horizon=s)
            stream.run()
        return stream.chunk()

    constant_in_x = lambda x, tau: drift * (1 + tau.reshape(-1)[-1])  # noqa: E731 - dv/dx = 0: J = I
    np.testing.assert_allclose(chunk(constant_in_x, True), chunk(constant_in_x, False), rtol=1e-6, atol=1e-6)
    linear = lambda x, tau: x @ mix + drift  # noqa: E731 - J = I - tau * mix^T: the two differ
    assert np.abs(chunk(linear, True) - chunk(linear, False)).max() > 1e-3
    unguided = RTCSampler(constant_in_x, schedule).stream(noise.clone())  # no prefix: plain sampling
    unguided.run()
    assert (
        np.abs(chunk(constant_in_x, True)[:d] - prefix[:d].numpy()).mean()
        < np.abs(unguided.chunk()[:d] - prefix[:d].numpy()).mean()
    )  # and it pulls the overlap toward the previous chunk


def test_the_stop_gradient_rtc_schedule_is_not_the_vjp_one_and_costs_no_vjp(tiny):
    from faster.runtime.latency import LatencyProfile

    obs, d, s, noise, target = _rtc_case(tiny)
    chunks = {}
    for schedule in ("rtc", "rtc-sg"):
        stream = tiny.stream(obs, delay=d, prefix=target, horizon=s, schedule=schedule, noise=noise)
        stream.run()
        chunks[schedule] = stream.chunk()
    assert np.abs(chunks["rtc-sg"] - chunks["rtc"]).max() > 1e-6
    hand = LatencyProfile("hand", t_vlm=0.05, t_ae=0.03, t_full=0.2, rtc_factor=1.5)
    # the VJP is charged on the expert's share of the chunk only
    assert hand.chunk_latency("rtc") == pytest.approx(0.05 + 1.5 * 0.15)
    assert hand.chunk_latency("rtc-sg") == pytest.approx(0.2)


def _rtc_case(tiny):
    """An observation, d = 2, s = 3, seeded noise and a previous chunk's overlap of 0.7s."""
    cfg = tiny.config
    noise = torch.randn(cfg.horizon, cfg.action_dim, generator=torch.Generator().manual_seed(1))
    return tiny.example_observation(), 2, 3, noise, np.full((cfg.horizon - 3, cfg.action_dim), 0.7, dtype=np.float32)


@pytest.mark.parametrize("schedule", ["rtc", "rtc-sg"])
def test_rtc_pulls_the_overlap_toward_the_previous_chunk(tiny, schedule):
    cfg = tiny.config
    obs, d, s, noise, target = _rtc_case(tiny)
    plain = tiny.infer(obs, schedule="constant", noise=noise)
    stream = tiny.stream(obs, delay=d, prefix=target, horizon=s, schedule=schedule, noise=noise)
    events = list(stream)
    assert [e.index for e in events] == list(range(d, cfg.horizon))
    assert {e.step for e in events} == {cfg.num_steps}
    guided = stream.chunk()
    err_plain = np.abs(plain[:d] - 0.7).mean()
    err_rtc = np.abs(guided[:d] - 0.7).mean()
    assert err_rtc < 0.5 * err_plain


def test_nan_from_the_model_is_caught_not_streamed(tiny, monkeypatch):
    calls = {"n": 0}
    real = tiny.model.velocity

    def broken(cache, x, tau):
        calls["n"] += 1
        v = real(cache, x, tau)
        return v * float("nan") if calls["n"] == 2 else v

    monkeypatch.setattr(tiny.model, "velocity", broken)
    got = []
    with pytest.raises(NonFiniteError, match="step 2"):
        for e in tiny.stream(tiny.example_observation()):
            got.append(e)
    assert [e.step for e in got] == [1]


BAD_OBSERVATIONS = [
    (lambda o: o.pop("state"), InvalidArgumentError, "missing"),
    (lambda o: o.pop("images"), InvalidArgumentError, "missing"),
    (lambda o: o.update(extra=1), InvalidArgumentError, "unknown fields"),
    (lambda o: o.update(images=np.zeros((1, 32, 32, 3), np.uint8)), ShapeError, "images"),
    (lambda o: o.update(images=o["images"].astype(np.float32)), DTypeError, "images"),
    (lambda o: o.update(state=np.full(o["state"].shape, np.nan, np.float32)), NonFiniteError, "state"),
    (lambda o: o.update(state=np.zeros(3, np.float32)), ShapeError, "state"),
    (lambda o: o.update(state=np.array(["a"] * o["state"].shape[0])), DTypeError, "state"),
    (lambda o: o.update(prompt=5), DTypeError, "prompt"),
    (lambda o: o.update(prompt=np.array(["reach", "grasp"])), ShapeError, "prompt"),
    (lambda o: o.update(prompt=np.array(1.0)), DTypeError, "prompt"),
    (lambda o: o.update(prompt=np.array(None, dtype=object)), DTypeError, "prompt"),
    (lambda o: o.update(prompt=b"\xff reach"), InvalidArgumentError, "prompt"),
]


def test_the_prompt_may_be_bytes_or_a_0d_array(tiny):
    from faster.policy.observation import validate_observation

    obs = tiny.example_observation()
    text = obs["prompt"]
    tokens = validate_observation(obs, tiny.config)["tokens"]
    expected = tiny.infer(obs, seed=3)
    for prompt in (np.array(text), np.array(text.encode()), np.array(text, dtype=object), text.encode(), np.str_(text)):
        np.testing.assert_array_equal(validate_observation({**obs, "prompt": prompt}, tiny.config)["tokens"], tokens)
    np.testing.assert_array_equal(tiny.infer({**obs, "prompt": np.array(text)}, seed=3), expected)
    other = validate_observation({**obs, "prompt": np.array("another task")}, tiny.config)["tokens"]
    assert not np.array_equal(other, tokens)  # the array's text is read, not a placeholder


@pytest.mark.parametrize("mutate,error,field", BAD_OBSERVATIONS)
def test_bad_observations_raise_a_named_faster_error(tiny, mutate, error, field):
    obs = tiny.example_observation()
    mutate(obs)
    with pytest.raises(error, match=field):
        tiny.stream(obs)
    with pytest.raises(FasterError):
        tiny.infer(obs)


def test_bad_stream_arguments(tiny):
    cfg = tiny.config
    obs = tiny.example_observation()
    with pytest.raises(ShapeError, match="delay"):
        tiny.stream(obs, delay=2, prefix=np.zeros((3, cfg.action_dim), np.float32))
    with pytest.raises(ShapeError, match="prefix"):
        tiny.stream(obs, delay=2, prefix=np.zeros((2, cfg.action_dim + 1), np.float32))
    with pytest.raises(InvalidArgumentError, match="prefix"):
        tiny.stream(obs, delay=2)
    with pytest.raises(NonFiniteError, match="prefix"):
        tiny.stream(obs, delay=1, prefix=np.full((1, cfg.action_dim), np.inf, np.float32))
    with pytest.raises(InvalidArgumentError, match="delay"):
        tiny.stream(obs, delay=cfg.horizon, prefix=np.zeros((cfg.horizon, cfg.action_dim), np.float32))
    with pytest.raises(InvalidArgumentError, match="horizon"):
        tiny.stream(obs, horizon=cfg.horizon + 1)
    with pytest.raises(InvalidArgumentError, match="horizon"):
        tiny.stream(obs, delay=1, prefix=np.zeros((1, cfg.action_dim), np.float32), horizon=cfg.horizon)
    with pytest.raises(InvalidArgumentError, match="schedule"):
        tiny.stream(obs, schedule="fast")
    with pytest.raises(ShapeError, match="noise"):
        tiny.stream(obs, noise=torch.zeros(3, 3))


def test_rtc_works_inside_inference_mode(tiny):
    cfg = tiny.config
    obs = tiny.example_observation()
    target = np.zeros((cfg.horizon - 2, cfg.action_dim), np.float32)
    noise = torch.randn(cfg.horizon, cfg.action_dim)
    outside = tiny.stream(obs, delay=1, prefix=target, horizon=2, schedule="rtc", noise=noise)
    outside.run()
    with torch.inference_mode():
        inside = tiny.stream(obs, delay=1, prefix=target, horizon=2, schedule="rtc", noise=noise)
        inside.run()
    np.testing.assert_allclose(inside.chunk(), outside.chunk(), rtol=1e-6, atol=1e-6)


def test_chunk_marks_rows_past_an_early_stop_as_not_final(tiny):
    cfg = tiny.config
    stream = tiny.stream(tiny.example_observation(), horizon=2)
    events = stream.run()
    chunk = stream.chunk()
    final = {e.index for e in events}
    for i in range(cfg.horizon):
        assert np.isnan(chunk[i]).all() == (i not in final)


def test_bfloat16_state_and_masked_arrays(tiny):
    obs = tiny.example_observation()
    obs["state"] = torch.zeros(tiny.config.state_dim, dtype=torch.bfloat16)
    assert tiny.infer(obs, seed=0).shape == (tiny.config.horizon, tiny.config.action_dim)
    obs["state"] = np.ma.masked_array(np.zeros(tiny.config.state_dim, np.float32))
    with pytest.raises(DTypeError, match="masked"):
        tiny.stream(obs)
    obs["state"] = np.zeros(tiny.config.state_dim, dtype=bool)
    with pytest.raises(DTypeError, match="state"):
        tiny.stream(obs)


def test_warns_once_past_the_trained_delay(tiny):
    policy = faster.Policy(tiny.model, meta={"train_config": {"max_delay": 1}})
    prefix = np.zeros((2, policy.config.action_dim), np.float32)
    with pytest.warns(UserWarning, match="trained with"):
        policy.stream(policy.example_observation(), delay=2, prefix=prefix)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        policy.stream(policy.example_observation(), delay=2, prefix=prefix)


def test_half_precision_checkpoint_loads_as_float32(tmp_path, tiny):
    ck = save_checkpoint(tmp_path / "half", tiny.model, dtype=torch.float16)
    full = save_checkpoint(tmp_path / "full", tiny.model)
    assert (ck / "model.safetensors").stat().st_size < 0.6 * (full / "model.safetensors").stat().st_size
    loaded = load_policy(ck)
    assert all(p.dtype == torch.float32 for p in loaded.model.state_dict().values())
    torch.testing.assert_close(loaded.model.action_std, tiny.model.action_std, rtol=0, atol=0)
    obs = tiny.example_observation()
    noise = torch.randn(tiny.config.horizon, tiny.config.action_dim)
    # float16 weights move a chunk by about 5e-4 (measured on 5 noises); a few times that, not 0.05
    np.testing.assert_allclose(loaded.infer(obs, noise=noise), tiny.infer(obs, noise=noise), rtol=0, atol=2e-3)


def test_relative_actions_come_back_in_robot_units(tiny_policy):
    policy = tiny_policy(fresh=True, relative_action_dims=3)  # its own: the test edits its weights
    obs = policy.example_observation()
    obs["state"] = np.linspace(-1, 1, policy.config.state_dim).astype(np.float32)
    d = 2
    prefix = np.arange(d * policy.config.action_dim, dtype=np.float32).reshape(d, -1) / 10
    zeros = torch.zeros(policy.config.horizon, policy.config.action_dim)
    stream = policy.stream(obs, delay=d, prefix=prefix, noise=zeros)
    stream.run()
    np.testing.assert_allclose(stream.chunk()[:d], prefix, atol=1e-5)
    # the same model output, read against a shifted state, shifts exactly the relative dims
    noise = torch.randn(policy.config.horizon, policy.config.action_dim)
    cache_free = policy.infer(obs, noise=noise)
    shifted = dict(obs, state=obs["state"].copy())
    shifted["state"][:3] += 0.5
    for layer in (policy.model.state_proj, policy.model.state_in):  # make the network blind to the shift
        layer.weight.data[:, :3] = 0
    a, b = policy.infer(obs, noise=noise), policy.infer(shifted, noise=noise)
    np.testing.assert_allclose(b[:, :3] - a[:, :3], 0.5, atol=1e-5)
    np.testing.assert_allclose(b[:, 3:], a[:, 3:], atol=1e-5)
    assert cache_free.shape == a.shape
