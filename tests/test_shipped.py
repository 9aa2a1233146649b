"""The checkpoints that ship in python/faster/checkpoints load and act with the right shapes."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import faster.sim as sim  # noqa: E402
from faster.policy import load_policy, shipped_checkpoints  # noqa: E402

EXPECTED = {f"{task}/{variant}" for task in ("reaction", "pick") for variant in ("faster", "rtc-train", "plain")}


def test_the_expected_checkpoints_ship():
    assert set(shipped_checkpoints()) >= EXPECTED


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_shipped_checkpoint_acts_on_a_simulator_observation(name):
    task = name.split("/")[0]
    policy = load_policy(name)
    cfg = policy.config
    assert (cfg.state_dim, cfg.action_dim, cfg.image_size) == (sim.STATE_DIM, sim.ACTION_DIM, 64)
    train_config = policy.meta["train_config"]
    assert train_config["mix_p"] == (0.5 if name.endswith("faster") else 0.0)
    assert (train_config["max_delay"] == 0) == name.endswith("plain")
    # sampled as trained: HAS after mixed training, the constant schedule for the p = 0 baselines
    assert policy.default_schedule == ("has" if name.endswith("faster") else "constant")
    env = sim.make(task)
    obs = env.reset(0)
    obs = {k: obs[k] for k in ("images", "state", "prompt")}
    chunk = policy.infer(obs, seed=0)
    assert chunk.shape == (cfg.horizon, sim.ACTION_DIM) and np.isfinite(chunk).all()
    d = 3
    events = list(policy.stream(obs, delay=d, prefix=chunk[:d], horizon=4))
    assert [e.index for e in events][:4] == [3, 4, 5, 6] and events[0].step == 1
    info = env.step(chunk[0])
    assert not info.done
    env.close()


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_each_shipped_checkpoint_is_what_its_make_rule_trains(name):
    """`make policies` reproduces the shipped files: each is copied from a stage's run, and the
    command recorded in the checkpoint is the one that stage's Makefile rule runs today."""
    import shutil
    import subprocess
    from pathlib import Path

    if shutil.which("make") is None:
        pytest.skip("make is not installed")
    root = Path(__file__).resolve().parents[1]
    target = f"python/faster/checkpoints/{name}"
    dry = subprocess.run(["make", "-n", "-B", target], cwd=root, capture_output=True, text=True, check=True).stdout
    (copy,) = [line.split() for line in dry.splitlines() if line.startswith("mkdir -p " + target)]
    source = copy[copy.index("cp") + 1].rsplit("/", 1)[0]  # cp SRC/model.safetensors SRC/config.json TARGET/
    assert copy[-1].rstrip("/") == target and copy[copy.index("cp") + 2] == f"{source}/config.json"
    (rule,) = [line.split() for line in dry.splitlines() if " train " in line and f"--out {source} " in line + " "]
    recorded = load_policy(name).meta["command"]
    assert recorded.split() == rule


# what a variant may set itself (the table of docs/policies.md "The shipped policies"); all else is shared
VARIANT_OPTIONS = {
    "mix_p",
    "max_delay",
    "delay_dist",
    "run_delays",
    "stale_prefix",
    "perception_lag",
    "prefix_noise",
    "prefix_dropout",
    "final_token_loss",
    "independent",
}


def _lineage(meta: dict) -> list[dict]:
    """A checkpoint's training configs, newest first: its own, then each init's that recorded one."""
    chain, m = [meta["train_config"]], meta.get("init")
    while m is not None and "train_config" in m:
        chain.append(m["train_config"])
        m = m.get("init")
    return chain


@pytest.mark.parametrize("task", ["reaction", "pick"])
def test_every_variant_of_a_task_gets_the_same_recipe_but_its_own_options(task):
    """Issue 14's fairness: the same base, demonstrations, steps, learning rates, seeds and rounds
    at every stage, each round collected by the variant itself; and every delay a prefix variant's
    cells run has at least its uniform share 1/(d_max + 1) of the training samples."""
    metas = {v: load_policy(f"{task}/{v}").meta for v in ("faster", "rtc-train", "plain")}
    chains = {v: _lineage(m) for v, m in metas.items()}
    assert len({len(c) for c in chains.values()}) == 1
    for level in range(len(chains["faster"])):
        configs = {v: c[level] for v, c in chains.items()}
        shared = set(configs["faster"]) - VARIANT_OPTIONS - {"out", "init", "aggregate"}
        for key in shared:
            assert len({json.dumps(c.get(key), sort_keys=True) for c in configs.values()}) == 1, (level, key)
        assert len({bool(c["aggregate"]) for c in configs.values()}) == 1
        for v, c in configs.items():  # each round was collected in the variant's own mode
            assert not c["aggregate"] or c["aggregate"].rstrip("/").endswith("/" + v)
    # one base for all: the oldest recorded config is the base's, or a stage fine-tuned from it
    assert all("runs/base" in (c[-1]["out"], c[-1]["init"]) for c in chains.values())
    for v in ("faster", "rtc-train"):
        cfg, probs = metas[v]["train_config"], metas[v]["delay_probabilities"]
        assert cfg["run_delays"] and len(probs) == cfg["max_delay"] + 1
        for d in cfg["run_delays"]:
            assert probs[d] >= 1 / (cfg["max_delay"] + 1) - 1e-6, (v, d)


@pytest.mark.slow
def test_rollout_command_runs_the_shipped_policy_and_writes_json(tmp_path):
    import json

    from faster.cli import main

    out = tmp_path / "r.json"
    assert (
        main(["rollout", "--task", "reaction", "--episodes", "2", "--seed", "7", "--json", str(out), "--no-progress"])
        == 0
    )
    result = json.loads(out.read_text())
    assert result["agent"] == "policy" and len(result["scores"]) == 2
    assert set(result["scores"]) <= {0.0, 0.5, 1.0}
    lo, hi = result["score_ci"]
    assert lo <= result["score_mean"] <= hi
