"""The pilot study (faster.studies.pilot, `faster study`)."""

import numpy as np
import pytest

from faster.policy import load_policy
from faster.studies import pilot
from faster.training.data import EpisodeDataset, synthetic_episodes


def _dataset(policy):
    return EpisodeDataset(
        synthetic_episodes(3, seed=5, state_dim=policy.config.state_dim, action_dim=policy.config.action_dim)
    )


def test_straightness_and_deviation_follow_their_definitions(tiny):
    from faster.studies.openloop import held_out_samples

    ds = _dataset(tiny)
    result = pilot.pilot_study(tiny, ds, samples=3, seed=1, progress=False)
    h, n = tiny.config.horizon, tiny.config.num_steps
    assert np.asarray(result["straightness"]["mean"]).shape == (h,)
    dev = np.asarray(result["deviation"]["mean"])
    assert dev.shape == (n, h) and np.allclose(dev[-1], 0, atol=1e-5)  # the last estimate is the output
    # by hand for the same three samples: a plain Euler loop, the constant schedule
    s_hand = []
    for obs, _, noise in held_out_samples(tiny, ds, 3, seed=1):
        v_fn = tiny.velocity_fn(tiny.encode(obs))
        import torch

        x = torch.from_numpy(noise.copy())
        vs = []
        for j in range(n):
            tau = torch.full((h,), 1 - j / n)
            v = v_fn(x, tau)
            vs.append(v.numpy().copy())
            x = x - v / n
        a0 = x.numpy()
        s_hand.append(sum(((noise - a0 - v) ** 2).sum(-1) / n for v in vs))
    np.testing.assert_allclose(result["straightness"]["mean"], np.mean(s_hand, 0), rtol=1e-4, atol=1e-6)


def test_a_straight_field_has_zero_straightness(tiny):
    class Straight:  # the exact flow to a fixed chunk: v = A^1 - A^0 all along the path
        config = tiny.config

        def schedule(self, kind):
            return tiny.schedule(kind)

        def encode(self, obs):
            return None

        def velocity_fn(self, cache):
            target = np.linspace(-1, 1, tiny.config.horizon * tiny.config.action_dim, dtype=np.float32)
            target = target.reshape(tiny.config.horizon, tiny.config.action_dim)
            import torch

            return lambda x, tau: (x - torch.from_numpy(target)) / torch.clamp(tau, min=1e-6)[:, None]

    result = pilot.pilot_study(Straight(), _dataset(tiny), samples=2, progress=False)
    assert np.abs(result["straightness"]["mean"]).max() < 1e-8
    assert np.abs(np.asarray(result["deviation"]["mean"])).max() < 1e-5  # every estimate is the output


def test_the_study_command_prints_tables_and_writes_a_plot(tmp_path, capsys):
    import faster.cli
    from faster.training.data import write_dataset

    data = tmp_path / "heldout"
    policy = load_policy("reaction")
    write_dataset(
        data,
        synthetic_episodes(
            2,
            seed=3,
            state_dim=policy.config.state_dim,
            action_dim=policy.config.action_dim,
            image_size=policy.config.image_size,
        ),
    )
    assert (
        faster.cli.main(["study", "--data", str(data), "--samples", "4", "--out", str(tmp_path / "o"), "--no-progress"])
        == 0
    )
    out = capsys.readouterr().out
    assert "Straightness S(A)" in out and "Hit times u_i" in out and "early straighter" in out
    assert (tmp_path / "o" / "pilot_reaction_faster_constant.png").stat().st_size > 0
    assert faster.cli.main(["study", "--data", str(tmp_path / "missing")]) == 2  # a clear error


@pytest.mark.slow
def test_the_study_collects_its_held_out_demonstrations_when_they_are_missing(tmp_path, monkeypatch, capsys):
    pytest.importorskip("mujoco")
    import faster.cli
    import faster.sim.rollout as rollout

    monkeypatch.chdir(tmp_path)  # the default data/TASK-heldout is relative to the working directory
    monkeypatch.setattr(rollout, "HELDOUT_EPISODES", 2)  # `make data` collects 20
    args = ["study", "--samples", "4", "--out", str(tmp_path / "o"), "--no-progress"]
    assert faster.cli.main(args) == 0
    out = capsys.readouterr().out
    assert "collecting 2 expert episodes of reaction from seed 50000" in out and "Straightness S(A)" in out
    data = EpisodeDataset.load(tmp_path / "data" / "reaction-heldout")
    assert len(data) == 2 and data.meta["collect"]["seed"] == rollout.HELDOUT_SEED == 50_000
    assert data.meta["seeds"][0] >= 50_000

    def no_collect(*a, **k):
        raise AssertionError("the held-out demonstrations were collected again")

    monkeypatch.setattr(rollout, "collect", no_collect)  # the second run uses what the first collected
    assert faster.cli.main(args) == 0
    assert "collecting" not in capsys.readouterr().out
