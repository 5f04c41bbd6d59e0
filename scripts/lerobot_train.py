#!/usr/bin/env python3
"""Trains a LeRobot DiffusionPolicy on a disco play dataset, for disco to evaluate.

    python scripts/lerobot_train.py PLAY_DATASET OUT [--steps 1000] [--batch-size 64]
    disco eval --policy OUT --task drawer_open ...

The network is the size of disco's ``cpu`` preset (U-Net down_dims 64/128/256, kernel 5,
FiLM, step embedding 256), 2 observation frames, chunks of 16, 8 executed, sampled with
DDIM-10 over the 100-step squaredcos schedule, observation.environment_state normalised
MIN_MAX like disco's (LeRobot leaves ENV features unnormalised by default). Training is
LeRobot's own recipe (``policy.forward`` loss, Adam with its weight decay, gradient clip 10,
cosine schedule) with disco's warmup of 100 steps; LeRobot keeps no EMA. Writes what
``save_pretrained`` writes, policy and processors. Needs ``lerobot`` and ``torch``.
"""

from __future__ import annotations

import argparse
import json
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("out")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args()

    import torch
    from diffusers.optimization import get_scheduler
    from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    torch.manual_seed(args.seed)
    meta = json.load(open(f"{args.dataset}/meta/info.json"))
    shape = lambda name: tuple(meta["features"][name]["shape"])  # noqa: E731
    cfg = DiffusionConfig(
        input_features={
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=shape("observation.state")),
            "observation.environment_state": PolicyFeature(
                type=FeatureType.ENV, shape=shape("observation.environment_state")
            ),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=shape("action"))},
        normalization_mapping={
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MIN_MAX,
            "ENV": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        },
        down_dims=(64, 128, 256),
        diffusion_step_embed_dim=256,
        noise_scheduler_type="DDIM",
        num_inference_steps=10,
        scheduler_warmup_steps=100,
        device="cpu",
    )
    fps = meta["fps"]
    delta = {
        "observation.state": [i / fps for i in cfg.observation_delta_indices],
        "observation.environment_state": [i / fps for i in cfg.observation_delta_indices],
        "action": [i / fps for i in cfg.action_delta_indices],
    }
    dataset = LeRobotDataset("local/disco-play", root=args.dataset, delta_timestamps=delta)
    policy = DiffusionPolicy(cfg)
    policy.train()
    pre, post = make_pre_post_processors(cfg, dataset_stats=dataset.meta.stats)
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=args.batch_size, shuffle=True, drop_last=True, num_workers=args.workers
    )
    params = cfg.get_optimizer_preset()
    optimizer = torch.optim.Adam(
        policy.parameters(), lr=params.lr, betas=params.betas, eps=params.eps, weight_decay=params.weight_decay
    )
    schedule = get_scheduler("cosine", optimizer, num_warmup_steps=100, num_training_steps=args.steps)
    step, start, losses = 0, time.time(), []
    while step < args.steps:
        for batch in loader:
            batch = pre(batch)
            loss, _ = policy.forward(batch)
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0)
            optimizer.step()
            schedule.step()
            losses.append(loss.item())
            step += 1
            if step % 100 == 0:
                print(f"step {step}: loss {sum(losses[-100:]) / 100:.4f} ({time.time() - start:.0f} s)", flush=True)
            if step == args.steps:
                break
    policy.save_pretrained(args.out)
    pre.save_pretrained(args.out)
    post.save_pretrained(args.out)
    print(json.dumps({"steps": step, "batch_size": args.batch_size, "final_loss": sum(losses[-100:]) / 100,
                      "first_loss": losses[0], "wall_s": round(time.time() - start, 1), "out": args.out}))


if __name__ == "__main__":
    main()
