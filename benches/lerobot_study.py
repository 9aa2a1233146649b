"""The LeRobot study's first step: a shrunk SmolVLA for a LeRobotDataset v3, with its processors.

    .venv/bin/python benches/lerobot_study.py init --data data/pick-v3 --out runs/lerobot/pick/init

(`--type faster_smolvla`: the same policy, weight for weight, as the plugin's type, for
lerobot-train's `--policy.path`: the SO-101 study's two inits, `make so101-study`.)
(`make lerobot-policies` runs it per task, then fine-tunes the variants from it: the Makefile's
"LeRobot study" rules.) The policy is lerobot's own ``SmolVLAPolicy`` on a tiny SmolVLM written
into ``OUT/vlm`` (faster.integrations.lerobot.tiny: ``--width`` wide, ``--layers`` deep, one
small vision layer), with the dataset's features (its cameras, state and action sizes), a chunk
of ``--horizon`` actions, N = 10, and every weight trainable (no pretrained VLM exists here: the
VLM is trained with the expert, as this project's own VLA is). Its pre- and post-processors are
made from the dataset's statistics and saved beside it, so ``faster train --init lerobot:OUT``
and ``faster eval --policy MODE=lerobot:...`` take it in the robot's units.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402

from faster.integrations.lerobot import tiny  # noqa: E402
from faster.integrations.lerobot.dataset import read_dataset  # noqa: E402


def init(data: Path, out: Path, width: int, layers: int, horizon: int, seed: int, policy_type: str = "smolvla") -> Path:
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.utils.feature_utils import dataset_to_policy_features

    ds = read_dataset(data, horizon=horizon)
    features = dataset_to_policy_features(ds.meta.features)
    inputs = {k: f for k, f in features.items() if k != "action"}
    outputs = {"action": features["action"]}
    cams = [f for f in inputs.values() if f.type.value == "VISUAL"]
    size = int(cams[0].shape[-1])
    vlm = tiny.write_tiny_smolvlm(out / "vlm", width=width, layers=layers, image_size=size)
    state_dim, action_dim = int(inputs["observation.state"].shape[0]), int(outputs["action"].shape[0])
    policy = tiny.tiny_smolvla(
        vlm,
        action_dim=action_dim,
        state_dim=state_dim,
        cameras=len(cams),
        chunk_size=horizon,
        image_size=size,
        seed=seed,
        policy_type=policy_type,
        train_expert_only=False,  # no pretrained VLM here: it is trained with the expert
        freeze_vision_encoder=False,
        num_vlm_layers=layers,
        tokenizer_max_length=16,
        input_features=inputs,  # the dataset's own feature names
        output_features=outputs,
    )
    pre, post = make_pre_post_processors(policy.config, dataset_stats=ds.meta.stats)
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    n = sum(p.numel() for p in policy.parameters())
    record = {"data": str(data), "type": policy_type, "width": width, "layers": layers, "horizon": horizon}
    record.update(seed=seed, parameters=n)
    (out / "init.json").write_text(json.dumps(record, indent=1) + "\n")
    print(
        f"wrote {out}: SmolVLA of {n:,} parameters for {data} "
        f"(cameras of {size} px, state {state_dim}, action {action_dim})"
    )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("init", help="a shrunk SmolVLA for a v3 dataset, with its processors")
    p.add_argument("--data", type=Path, required=True, help="the LeRobotDataset v3 root")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--width", type=int, default=128, help="the SmolVLM text model's width")
    p.add_argument("--layers", type=int, default=4)
    p.add_argument("--horizon", type=int, default=30, help="the chunk H (the shipped VLA's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--type",
        default="smolvla",
        choices=["smolvla", "faster_smolvla"],
        help="LeRobot's type (faster_smolvla: the plugin's; the same seed gives the same weights)",
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    init(args.data, args.out, args.width, args.layers, args.horizon, args.seed, args.type)


if __name__ == "__main__":
    main()
