#!/usr/bin/env python3
"""A disco policy exported as a LeRobot DiffusionPolicy gives disco's action chunks.

    disco export lerobot RUN EXPORT
    python scripts/lerobot_roundtrip.py RUN EXPORT PLAY_DATASET [--histories 64] [--seed 0]

Loads EXPORT with LeRobot's own ``DiffusionPolicy.from_pretrained`` and
``make_pre_post_processors``, takes ``--histories`` observation histories from the dataset,
draws one initial noise per history, and samples a chunk from each with LeRobot (its
preprocessor, ``generate_actions(batch, noise)``, its postprocessor) and with disco
(``disco._disco.sample_from_noise`` on RUN). Prints the versions and the largest absolute
difference of the executed actions as JSON. Needs ``lerobot`` and ``torch`` beside the
``disco`` package; nothing in disco depends on them.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("export")
    ap.add_argument("dataset")
    ap.add_argument("--histories", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    import torch
    import lerobot
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    import disco
    from disco import _disco

    policy = DiffusionPolicy.from_pretrained(args.export)
    policy.eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=args.export)
    cfg = policy.config
    state_dim = cfg.input_features["observation.state"].shape[0]

    data = disco.Dataset(args.dataset)
    frames = np.concatenate([data["observation.state"], data["observation.environment_state"]], axis=1)
    rng = np.random.default_rng(args.seed)
    # Histories inside one episode: frames t - n_obs + 1 .. t.
    starts = []
    for start, end in data.episodes:
        starts.extend(range(start, end - cfg.n_obs_steps + 1))
    picked = rng.choice(starts, size=args.histories, replace=False)
    histories = np.stack([frames[s : s + cfg.n_obs_steps] for s in picked]).astype(np.float32)
    action_dim = cfg.output_features["action"].shape[0]
    noise = rng.standard_normal((args.histories, cfg.horizon, action_dim)).astype(np.float32)

    with torch.no_grad():
        batch = {
            "observation.state": torch.from_numpy(histories[..., :state_dim]),
            "observation.environment_state": torch.from_numpy(histories[..., state_dim:]),
        }
        normed = pre(batch)
        actions = policy.diffusion.generate_actions(normed, noise=torch.from_numpy(noise))
        lerobot_actions = post(actions).numpy()

    chunks = _disco.sample_from_noise(args.run, histories, noise)
    now = cfg.n_obs_steps - 1
    disco_actions = chunks[:, now : now + cfg.n_action_steps]
    diff = np.abs(lerobot_actions - disco_actions)
    print(json.dumps({
        "histories": args.histories,
        "seed": args.seed,
        "n_obs_steps": cfg.n_obs_steps,
        "horizon": cfg.horizon,
        "n_action_steps": cfg.n_action_steps,
        "num_inference_steps": cfg.num_inference_steps,
        "max_abs_diff": float(diff.max()),
        "mean_abs_diff": float(diff.mean()),
        "action_range": [float(disco_actions.min()), float(disco_actions.max())],
        "versions": {"lerobot": lerobot.__version__ if hasattr(lerobot, "__version__") else "?",
                     "torch": torch.__version__, "disco": disco.__version__,
                     "python": platform.python_version()},
    }, indent=2))
    return 0 if diff.max() <= 1e-4 else 1


if __name__ == "__main__":
    sys.exit(main())
