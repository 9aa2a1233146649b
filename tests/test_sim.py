"""The MuJoCo arm: assets, determinism, experts, rendering, bad actions, the collector."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("torch")

import faster.sim as sim  # noqa: E402
from faster.errors import InvalidArgumentError, NonFiniteError, ShapeError  # noqa: E402
from faster.sim.assets import ASSET_FILES, franka_assets_dir  # noqa: E402
from faster.sim.rollout import Perturbation, bootstrap_ci, collect, run_episode  # noqa: E402
from faster.training.data import ChunkLoader, EpisodeDataset  # noqa: E402


@pytest.fixture(scope="module", params=sim.TASKS)
def env(request):
    e = sim.make(request.param)
    yield e
    e.close()


def test_asset_files_exist_and_compile():
    root = franka_assets_dir()
    assert all((root / f).is_file() for f in ASSET_FILES)
    for task in sim.TASKS:
        from faster.sim.scene import build_model

        m = build_model(task)
        assert m.opt.timestep == pytest.approx(1 / 600) and m.nu == (7 if task == "reaction" else 9)


def test_observation_shapes_and_rendering(env):
    obs = env.reset(3)
    assert set(obs) == {"images", "state", "prompt", "time"}
    assert obs["images"].shape == (1, 64, 64, 3) and obs["images"].dtype == np.uint8
    assert obs["images"].std() > 5  # not a constant image
    assert obs["state"].shape == (sim.STATE_DIM,) and obs["state"].dtype == np.float32
    env.step(env.expert_action(obs), obs_time=obs["time"])
    assert env.observe()["time"] == pytest.approx(1 / sim.CONTROL_HZ)


def test_a_seeded_episode_is_bit_for_bit_repeatable(env):
    def trace():
        obs = env.reset(11)
        states, images = [], []
        for _ in range(45):
            env.step(env.expert_action(obs), obs_time=obs["time"])
            obs = env.observe()
            states.append(obs["state"])
            images.append(obs["images"])
        return np.stack(states), np.stack(images)

    s1, i1 = trace()
    s2, i2 = trace()
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(i1, i2)
    assert np.abs(s1[-1] - s1[0]).max() > 0.01  # something moved


@pytest.mark.parametrize("task,seeds", [("reaction", [1, 2, 4]), ("pick", [0, 1])])
def test_the_expert_solves_fixed_seeds(task, seeds):
    env = sim.make(task, render=False)
    for seed in seeds:
        result = run_episode(env, seed, env.expert_action)
        assert result["score"] == 1.0, (task, seed, result["details"])
        assert result["failure"] is None
        assert all(a.obs_time is not None and a.obs_time <= a.time + 1e-9 for a in env.executed)


def test_the_event_time_is_when_the_ball_starts_to_move():
    env = sim.make("reaction", render=False)
    for seed in range(12):
        obs = env.reset(seed)
        seen = []
        while not env.info.done and len(seen) < 2:
            env.step(env.hold_action(), obs_time=obs["time"])
            obs = env.observe()
            event = env.info.event_time
            if event is not None and obs["time"] > event:
                seen.append(obs["state"][20])
        # every observation captured strictly after the event shows the ball in flight (a crossing ahead)
        assert seen and seen[0] > 0.3, (seed, env.info.event_time, seen)


def test_the_state_reports_the_predicted_crossing():
    from faster.sim.reaction import PLANE_X, predict_crossing

    env = sim.make("reaction", render=False)
    obs = env.reset(2)
    assert np.all(obs["state"][18:21] == 0)  # waiting on the launcher: no crossing
    target = env.info.details["target"]
    while env.info.event_time is None and not env.info.done:  # (a step after the end does nothing)
        env.step(env.hold_action())
    assert env.info.event_time is not None, "the ball was never launched"
    obs = env.observe()
    hit_y, hit_z, t_cross = obs["state"][18:21]
    # right after the launch the ballistic prediction is where the launcher aimed
    assert abs(hit_y - target[1]) < 1e-3 and abs(hit_z - target[2]) < 1e-3
    assert abs(t_cross - (env.info.details["flight"] - (obs["time"] - env.info.event_time))) < 1e-3
    assert predict_crossing([PLANE_X - 0.2, 0, 0.5], [-3.0, 0, 0]) is None  # past the plane
    assert predict_crossing([2.0, 0, 0.5], [0.2, 0, 0]) is None  # flying away


def test_reaction_records_the_launch_and_scores_a_miss_as_zero():
    env = sim.make("reaction", render=False)
    obs = env.reset(5)
    hold = env.hold_action()
    while not env.info.done:  # never move: the ball flies past
        env.step(hold, obs_time=obs["time"])
        obs = env.observe()
    assert env.info.event_time is not None and 0.6 <= env.info.event_time <= 1.6
    assert env.info.score == 0.0 and env.info.details["hit_time"] is None


def test_the_event_step_is_the_first_observation_of_the_flying_ball_and_the_expert_holds_before_it(tmp_path):
    env = sim.make("reaction")
    r = run_episode(env, 7, env.expert_action, record=True)
    ep = r["episode"]
    e = sim.event_step(ep.prompt, ep.state)
    launch = env.info.event_time
    assert e is not None and ep.timestamps[e - 1] < launch <= ep.timestamps[e]  # the first capture after it
    np.testing.assert_array_equal(ep.actions[:e], np.repeat(ep.actions[:1], e, 0))  # one pre-launch course
    assert np.abs(ep.actions[e] - ep.actions[e - 1]).max() > 0.05  # ... which the expert leaves at once
    quiet = np.zeros_like(ep.state)
    assert sim.event_step(ep.prompt, quiet) is None  # the ball never flew
    assert sim.event_step("put the cube in the bin", ep.state) is None  # pick has no event
    env.close()


def test_bad_actions(env):
    obs = env.reset(0)
    with pytest.raises(ShapeError, match="action"):
        env.step(np.zeros(7))
    with pytest.raises(NonFiniteError, match="action"):
        env.step(np.full(8, np.nan))
    info = env.step(np.full(8, 100.0), obs_time=obs["time"])  # far outside the limits: clipped
    assert info.details["clipped"] == 8 and not info.done
    assert (env.executed[-1].action <= env.action_high + 1e-6).all()


def test_instability_ends_the_episode_with_a_recorded_failure():
    env = sim.make("pick", render=False)
    env.reset(0)
    for _ in range(3):
        env.step(env.hold_action())
    before = env.time
    q = env.state()[:7].copy()
    env.data.qvel[:] = np.nan  # inject a blown-up state
    info = env.step(env.hold_action())
    assert info.done and info.failure == "unstable" and info.score == 0.0
    assert env.time >= before and np.isfinite(env.state()).all()  # no jump back to t = 0
    np.testing.assert_allclose(env.state()[:7], q, atol=1e-6)
    n = len(env.executed)
    env.step(np.full(8, 100.0))  # nothing runs (or is recorded) after the end
    assert len(env.executed) == n


def test_collector_writes_episodes_the_trainer_reads(tmp_path):
    result = collect("reaction", 2, tmp_path / "ds", seed=1, progress=False)
    assert result["episodes"] == 2
    ds = EpisodeDataset.load(tmp_path / "ds")
    assert ds.state_dim == sim.STATE_DIM and ds.action_dim == sim.ACTION_DIM and ds.image_size == 64
    assert ds.meta["task"] == "reaction" and len(ds.meta["seeds"]) == 2
    batch = ChunkLoader(ds, horizon=16, max_prompt_tokens=16).sample(4)
    assert batch["actions"].shape == (4, 16, sim.ACTION_DIM)
    ep = ds.episodes[0]
    np.testing.assert_allclose(np.diff(ep.timestamps), 1 / sim.CONTROL_HZ, atol=1e-9)


def test_dart_labels_are_the_experts_while_perturbed_actions_run():
    env = sim.make("reaction")
    seed = 3
    p = Perturbation(noise=0.02, event_lag=4)
    r = run_episode(env, seed, env.expert_action, record=True, perturbation=p)
    labels = r["episode"].actions
    ran = np.stack([e.action for e in env.executed])
    assert labels.shape == ran.shape
    assert np.abs(labels[:, :7] - ran[:, :7]).max() > 0.01  # the executed targets were perturbed
    # the labels are the expert's answers to the observations it saw: replay them
    env.reset(seed)
    replay = Perturbation(noise=0.02, event_lag=4)
    again = run_episode(env, seed, env.expert_action, record=True, perturbation=replay)["episode"]
    np.testing.assert_array_equal(again.actions, labels)  # deterministic for the seed
    np.testing.assert_array_equal(labels, np.clip(labels, env.action_low, env.action_high))
    # the event lag: right after the launch, the pre-launch command keeps running for a while
    lag_env = sim.make("reaction")
    lagged = run_episode(lag_env, seed, lag_env.expert_action, record=True, perturbation=Perturbation(event_lag=6))
    launch = int(np.argmax([e.time >= lag_env.info.event_time for e in lag_env.executed]))
    lag = int(np.random.default_rng([seed, 0xDA27]).integers(0, 7))
    ran = np.stack([e.action for e in lag_env.executed])
    lab = lagged["episode"].actions
    if lag:
        np.testing.assert_array_equal(ran[launch : launch + lag], np.repeat(ran[launch - 1 : launch], lag, 0))
        assert np.abs(lab[launch] - ran[launch]).max() > 0.05  # the expert already answers the launch
    np.testing.assert_array_equal(ran[launch + lag :], lab[launch + lag :])
    with pytest.raises(ValueError):
        Perturbation(noise=-1.0)
    env.close()
    lag_env.close()


def test_bootstrap_ci_brackets_the_mean():
    lo, hi = bootstrap_ci([0, 1, 1, 0.5, 1, 1, 0, 1])
    assert lo < np.mean([0, 1, 1, 0.5, 1, 1, 0, 1]) < hi
    assert bootstrap_ci([1.0] * 5) == (1.0, 1.0)


@pytest.mark.slow
def test_parallel_collection_gives_the_same_dataset(tmp_path):
    collect("reaction", 2, tmp_path / "one", seed=4, progress=False)
    collect("reaction", 2, tmp_path / "two", seed=4, progress=False, workers=2)
    a, b = EpisodeDataset.load(tmp_path / "one"), EpisodeDataset.load(tmp_path / "two")
    assert a.meta["seeds"] == b.meta["seeds"]
    for x, y in zip(a.episodes, b.episodes):
        np.testing.assert_array_equal(x.actions, y.actions)
        np.testing.assert_array_equal(x.images, y.images)


def _same_dataset(a, b):
    """Bit for bit, but for the --out each one's command names."""
    da, db = EpisodeDataset.load(a), EpisodeDataset.load(b)
    ma, mb = dict(da.meta), dict(db.meta)
    assert ma.pop("command").replace(str(a), "OUT") == mb.pop("command").replace(str(b), "OUT")
    assert ma == mb
    assert [e["file"] for e in json.loads((a / "dataset.json").read_text())["episodes"]] == [
        e["file"] for e in json.loads((b / "dataset.json").read_text())["episodes"]
    ]
    assert len(da) == len(db)
    for x, y in zip(da.episodes, db.episodes):
        assert (x.seed, x.prompt) == (y.seed, y.prompt)
        for field in ("images", "state", "actions", "timestamps"):
            np.testing.assert_array_equal(getattr(x, field), getattr(y, field))
            assert getattr(x, field).dtype == getattr(y, field).dtype
    assert sorted(p.name for p in a.iterdir()) == sorted(p.name for p in b.iterdir())  # no leftovers


@pytest.mark.slow
def test_an_interrupted_collection_resumes_to_the_dataset_of_a_straight_run(tmp_path, monkeypatch):
    import faster.sim.rollout as rollout

    straight = tmp_path / "straight"
    collect("reaction", 4, straight, seed=4, progress=False)
    out = tmp_path / "resumed"
    real_write = rollout.write_episode
    writes = []

    def interrupted_write(path, index, ep):  # Ctrl-C while the second kept episode is being written
        writes.append(ep.seed)
        if len(writes) == 2:
            raise KeyboardInterrupt
        return real_write(path, index, ep)

    monkeypatch.setattr(rollout, "write_episode", interrupted_write)
    with pytest.raises(KeyboardInterrupt):
        collect("reaction", 4, out, seed=4, progress=False, workers=2)
    monkeypatch.setattr(rollout, "write_episode", real_write)
    # what finished is on disk already; the index is not, so nobody trains on half a dataset
    progress = json.loads((out / "collect.json").read_text())
    assert [e["seed"] for e in progress["episodes"]] == writes[:1] and (out / "episode_000000.npz").is_file()
    assert not (out / "dataset.json").exists()
    with pytest.raises(InvalidArgumentError, match="has not finished"):
        EpisodeDataset.load(out)
    with pytest.raises(InvalidArgumentError, match="unfinished collection of another command"):
        collect("reaction", 4, out, seed=5, progress=False)

    # rerun, asking for 2: only the seeds not done yet run; then 4 extends the finished dataset
    real_episode = rollout._expert_episode
    ran = []
    monkeypatch.setattr(rollout, "_expert_episode", lambda env, s, p: ran.append(s) or real_episode(env, s, p))
    first = collect("reaction", 2, out, seed=4, progress=False)
    assert first["episodes"] == 2 and first["resumed"] == 1
    assert ran[0] == 4 + len(progress["scores"])  # resumed after the last seed it had recorded
    assert EpisodeDataset.load(out).meta["seeds"] == EpisodeDataset.load(straight).meta["seeds"][:2]
    assert not (out / "collect.json").exists()
    result = collect("reaction", 4, out, seed=4, progress=False)
    assert result["resumed"] == 2 and len(ran) == len(set(ran))  # no seed ran twice
    _same_dataset(straight, out)

    # the finished command again: nothing runs, nothing is rewritten
    before, ran[:] = (out / "dataset.json").read_bytes(), []
    assert collect("reaction", 4, out, seed=4, progress=False)["episodes"] == 4 and ran == []
    assert (out / "dataset.json").read_bytes() == before
    with pytest.raises(InvalidArgumentError, match="holds 4 episodes of this collection, more than the 3"):
        collect("reaction", 3, out, seed=4, progress=False)


def test_an_interrupted_collect_command_says_how_to_resume(tmp_path, monkeypatch, capsys):
    import faster.cli
    import faster.sim.rollout as rollout

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(rollout, "collect", interrupted)
    out = tmp_path / "ds"
    assert faster.cli.main(["collect", "--task", "reaction", "--episodes", "3", "--out", str(out)]) == 130
    err = capsys.readouterr().err
    assert f"{out} keeps the episodes done: rerun the same command" in err and "Traceback" not in err


def test_a_collection_refuses_a_directory_it_did_not_make(tmp_path):
    from faster.training.data import synthetic_episodes, write_dataset

    done = tmp_path / "done"
    collect("reaction", 1, done, seed=4, progress=False)
    with pytest.raises(InvalidArgumentError, match="cannot resume or extend"):
        collect("reaction", 1, done, seed=5, progress=False)
    with pytest.raises(InvalidArgumentError, match="cannot resume or extend"):
        collect("reaction", 1, done, seed=4, image_size=32, progress=False)
    with pytest.raises(InvalidArgumentError, match="cannot resume or extend"):
        collect("reaction", 1, done, seed=4, progress=False, perturbation=Perturbation(noise=0.01))
    with pytest.raises(InvalidArgumentError, match="cannot resume or extend"):
        collect("pick", 1, done, seed=4, progress=False)
    write_dataset(tmp_path / "other", synthetic_episodes(1, length=3))  # a dataset, not a collection
    with pytest.raises(InvalidArgumentError, match="not made by `faster collect`"):
        collect("reaction", 1, tmp_path / "other", seed=4, progress=False)
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("mine")
    with pytest.raises(InvalidArgumentError, match="not a dataset"):
        collect("reaction", 1, tmp_path / "junk", seed=4, progress=False)
    assert EpisodeDataset.load(done).meta["seeds"] == [4]  # untouched


@pytest.mark.slow
def test_a_policy_runs_in_the_loop_synchronously(tiny_policy):
    from faster.sim.rollout import rollout

    policy = tiny_policy(state_dim=sim.STATE_DIM, action_dim=sim.ACTION_DIM)
    result = rollout("reaction", 1, seed=3, policy=policy, execution_horizon=4, progress=False)
    assert result["agent"] == "policy" and len(result["scores"]) == 1
    assert result["episodes_detail"][0]["steps"] > 10 and result["episodes_detail"][0]["failure"] is None


def test_a_suppressed_event_keeps_the_ball_on_its_launcher():
    from faster.sim.reaction import ReactionEnv

    real, quiet = sim.make("reaction"), ReactionEnv(suppress_event=True)
    seed = 2
    obs_r, obs_q = real.reset(seed), quiet.reset(seed)
    start = quiet.data.qpos[quiet.ball_qpos : quiet.ball_qpos + 3].copy()
    np.testing.assert_array_equal(start, quiet.start)
    while not quiet.info.done:
        if not real.info.done and real.info.event_time is None:  # up to the launch: the same episode
            np.testing.assert_array_equal(obs_r["images"], obs_q["images"])  # the ball visible, at rest
            np.testing.assert_array_equal(obs_r["state"], obs_q["state"])
            real.step(real.hold_action(), obs_time=obs_r["time"])
            obs_r = real.observe()
        quiet.step(quiet.hold_action(), obs_time=obs_q["time"])
        obs_q = quiet.observe()
        # held on the launcher at every physics step: it never moves (but for the one step of gravity,
        # g / 600^2 = 27 um, since the last hold, as before a launch)
        np.testing.assert_allclose(quiet.data.qpos[quiet.ball_qpos : quiet.ball_qpos + 3], start, rtol=0, atol=5e-5)
        assert quiet.info.event_time is None and np.all(obs_q["state"][18:21] == 0)  # no crossing predicted
    assert real.info.event_time is not None  # the same seed without suppression launches
    assert quiet.time == pytest.approx(quiet.max_time) and quiet.info.score == 0.0
    assert quiet.info.details["event_suppressed"] and quiet.info.details["target"] == real.info.details["target"]
    assert not np.array_equal(obs_r["images"], obs_q["images"])  # after the launch they differ
    real.close()
    quiet.close()


def _scores(env, seed, act):
    """One episode: the score and time after every control period."""
    obs = env.reset(seed)
    trace = []
    while not env.info.done:
        env.step(act(obs), obs_time=obs["time"])
        obs = env.observe()
        trace.append((env.info.score, env.time))
    return trace


def _completion(trace):
    final = trace[-1][0]
    return next(t for s, t in trace if s >= final) if final > 0 else None


def test_pick_records_its_completion_time_and_ends_on_success_not_before_the_former_limit():
    from faster.sim.pick import PickEnv

    env = sim.make("pick", render=False)
    assert env.max_time == 14.0 and PickEnv.success_time == 7.0
    trace = _scores(env, 0, env.expert_action)
    assert env.info.score == 1.0 and env.info.done and env.info.failure is None
    # done, retreated and holding well before 7 s: the episode still ends at 7 s, as the demonstrations did
    assert len(env.executed) == 210 and env.time == pytest.approx(7.0)
    t_done = env.info.details["completion_time"]
    assert t_done == _completion(trace) and 4.0 < t_done < 5.7  # the expert's phases take 5.7 s

    # an expert at half speed (it pauses 10 ticks in every 20, like sync under pi05-4060) needs
    # about twice its time: with the former 7 s limit it scored 0.5
    moving = [0]

    def slowed(obs):
        k = len(env.executed)
        if k % 20 >= 10:
            return env.hold_action()
        moving[0] += 1
        return env.expert_action({**obs, "time": (moving[0] - 1) / sim.CONTROL_HZ})

    trace = _scores(env, 0, slowed)
    assert dict((round(t, 6), s) for s, t in trace)[7.0] == 0.5  # the score at the former limit
    assert env.info.score == 1.0 and env.info.details["completion_time"] == _completion(trace) > 7.0
    assert env.time < env.max_time - 1.0  # ended on success (retreated), with a margin to the limit

    env.reset(1)
    for _ in range(5):
        env.step(env.hold_action())
    assert env.info.score == 0.0 and env.info.details["completion_time"] is None
    env.close()
