#!/usr/bin/env python3
"""Export a reference diffusion_policy checkpoint (`*.ckpt`) to safetensors + a JSON sidecar.

    python scripts/export_torch_checkpoint.py latest.ckpt out/policy
    # -> out/policy.safetensors, out/policy.json

Why: the Rust side (crate `disco-nn`) loads weights by their PyTorch state-dict keys from
safetensors and never unpickles anything. This script is the one place that needs torch.

What it does:
- `torch.load`s the workspace payload (dill pickles; `weights_only=False`, which torch >= 2.6
  no longer defaults to) and takes `state_dicts['ema_model']`, falling back to
  `state_dicts['model']` when the run had no EMA (the reference evaluates the EMA weights).
  A bare state dict (a dict of tensors) is accepted as well.
- Drops aliased tensors: robomimic's VisualCore registers the same modules twice
  (`backbone.*` and `nets.0.*`, `pool.*` and `nets.1.*`) and safetensors refuses shared
  storage. Of each group of identical aliases it keeps the key with the fewest numeric
  (Sequential-index) components, then the shortest, then the first in sort order; the sidecar
  lists every dropped key with the key it duplicates. Tensors that share storage without being
  the same view are cloned.
- Moves the LinearNormalizer (`normalizer.params_dict.<field>.{scale,offset,input_stats.*}`)
  into the sidecar in disco-nn's `LinearNormalizer` JSON form, so it is stored once and never
  recomputed; it is removed from the safetensors file.
- Casts floating-point tensors to float32 (the Rust loader reads F32); others are kept as is.
- Infers the ConditionalUnet1D config from the weight shapes under `model.` (so it works for
  every policy class, whatever its cfg layout), taking only `n_groups` from the cfg, and
  records the policy and scheduler settings from the resolved cfg.

Requirements: torch, safetensors, dill, omegaconf (and, for some checkpoints, the
`diffusion_policy` package importable, if the payload pickles its classes).
"""

import argparse
import json
import math
import os
import re
import sys

import dill
import torch
from safetensors.torch import save_file

UNET_PREFIX = "model."
NORMALIZER_PREFIX = "normalizer.params_dict."
SIDECAR_FORMAT = "disco-torch-export/1"


def load_payload(path):
    """torch.load with dill; `weights_only` only exists from torch 1.13 on."""
    with open(path, "rb") as f:
        try:
            return torch.load(f, pickle_module=dill, map_location="cpu", weights_only=False)
        except TypeError:
            f.seek(0)
            return torch.load(f, pickle_module=dill, map_location="cpu")


def pick_state_dict(payload, requested):
    """Returns (state_dict, which) from a workspace payload or a bare state dict."""
    if isinstance(payload, dict) and "state_dicts" in payload:
        dicts = payload["state_dicts"]
        order = [requested] if requested else ["ema_model", "model"]
        for name in order:
            if name in dicts:
                return dicts[name], name
        sys.exit(f"no state dict {order} in the checkpoint (has {sorted(dicts)})")
    if isinstance(payload, dict) and payload and all(torch.is_tensor(v) for v in payload.values()):
        return payload, "state_dict"
    sys.exit("not a diffusion_policy workspace checkpoint nor a state dict")


def alias_preference(key):
    parts = key.split(".")
    return (sum(p.isdigit() for p in parts), len(key), key)


def storage_of(t):
    try:
        return t.untyped_storage().data_ptr()
    except AttributeError:  # torch < 2.0
        return t.storage().data_ptr()


def dedupe(state_dict):
    """Returns (tensors, dropped) with identical aliases removed and other sharing cloned."""
    by_storage = {}
    for key, t in state_dict.items():
        if not torch.is_tensor(t):
            continue
        by_storage.setdefault(storage_of(t), []).append(key)

    tensors, dropped = {}, {}
    for keys in by_storage.values():
        views = {}
        for key in keys:
            t = state_dict[key]
            views.setdefault((t.storage_offset(), tuple(t.shape), t.stride(), t.dtype), []).append(key)
        shared = len(views) > 1
        for same in views.values():
            keep = min(same, key=alias_preference)
            for key in same:
                if key != keep:
                    dropped[key] = keep
            t = state_dict[keep].detach()
            # Distinct views of one storage: give each its own memory.
            tensors[keep] = t.clone().contiguous() if shared else t.contiguous()
    return tensors, dropped


def to_list(t):
    return [float(v) for v in t.detach().to(torch.float32).reshape(-1).tolist()]


def extract_normalizer(tensors):
    """Pops the normalizer tensors into {field: LinearNormalizer JSON}."""
    fields = {}
    for key in [k for k in tensors if k.startswith(NORMALIZER_PREFIX)]:
        rest = key[len(NORMALIZER_PREFIX):]
        m = re.fullmatch(r"(.+)\.(scale|offset)", rest) or re.fullmatch(
            r"(.+)\.input_stats\.(min|max|mean|std)", rest
        )
        if m is None:
            sys.exit(f"unrecognised normalizer tensor {key}")
        field, name = m.group(1), m.group(2)
        entry = fields.setdefault(field, {"input_stats": {}})
        values = to_list(tensors.pop(key))
        if ".input_stats." in rest:
            entry["input_stats"][name] = values
        else:
            entry[name] = values
    for field, entry in fields.items():
        stats = entry["input_stats"]
        missing = [n for n in ("scale", "offset") if n not in entry]
        missing += [f"input_stats.{n}" for n in ("min", "max", "mean", "std") if n not in stats]
        if missing:
            sys.exit(f"normalizer field {field} lacks {missing}")
        # JSON has no NaN. torch's std of a single sample is NaN and carries no information
        # (disco-nn stores 0 there); any other non-finite value is a broken normalizer.
        stats["std"] = [v if math.isfinite(v) else 0.0 for v in stats["std"]]
        for name, values in [("scale", entry["scale"]), ("offset", entry["offset"])] + [
            (f"input_stats.{n}", stats[n]) for n in ("min", "max", "mean")
        ]:
            if not all(math.isfinite(v) for v in values):
                sys.exit(f"normalizer {field}.{name} is not finite")
    return fields


def shape(tensors, key):
    full = UNET_PREFIX + key
    if full not in tensors:
        sys.exit(f"missing {full}: not a ConditionalUnet1D policy checkpoint?")
    return list(tensors[full].shape)


def infer_unet_config(tensors, n_groups):
    if any(k.startswith(UNET_PREFIX + "local_cond_encoder.") for k in tensors):
        sys.exit("local_cond_encoder present: local conditioning is not supported by disco-nn")
    levels = 0
    while UNET_PREFIX + f"down_modules.{levels}.0.blocks.0.block.0.weight" in tensors:
        levels += 1
    if levels == 0:
        sys.exit("no down_modules under model.: not a ConditionalUnet1D policy checkpoint?")
    down_dims = [shape(tensors, f"down_modules.{i}.0.blocks.0.block.0.weight")[0] for i in range(levels)]
    first = shape(tensors, "down_modules.0.0.blocks.0.block.0.weight")
    dsed = shape(tensors, "diffusion_step_encoder.1.weight")[1]
    cond_channels, cond_dim = shape(tensors, "down_modules.0.0.cond_encoder.1.weight")
    if cond_channels not in (down_dims[0], 2 * down_dims[0]):
        sys.exit(f"cond_encoder has {cond_channels} channels for {down_dims[0]} outputs")
    return {
        "input_dim": shape(tensors, "final_conv.1.weight")[0],
        "global_cond_dim": cond_dim - dsed,
        "diffusion_step_embed_dim": dsed,
        "down_dims": down_dims,
        "kernel_size": first[2],
        "n_groups": n_groups,
        "cond_predict_scale": cond_channels == 2 * down_dims[0],
    }


def resolved_cfg(payload):
    """The checkpoint's cfg as plain containers, resolved where possible (or None)."""
    cfg = payload.get("cfg") if isinstance(payload, dict) else None
    if cfg is None:
        return None
    from omegaconf import OmegaConf

    # The reference's train.py registers `eval` (used for derived dims); Hydra provides `now`
    # (used in run-dir and logging names). Register both as they define them.
    if not OmegaConf.has_resolver("eval"):
        OmegaConf.register_new_resolver("eval", eval)
    if not OmegaConf.has_resolver("now"):
        from datetime import datetime

        OmegaConf.register_new_resolver("now", lambda pattern: datetime.now().strftime(pattern))
    try:
        return OmegaConf.to_container(cfg, resolve=True)
    except Exception as err:  # an unresolvable interpolation somewhere
        print(f"warning: cfg not fully resolvable ({err})", file=sys.stderr)
    container = OmegaConf.to_container(cfg, resolve=False)
    try:  # the policy section is what the sidecar needs
        container["policy"] = OmegaConf.to_container(cfg.policy, resolve=True)
    except Exception as err:
        print(f"warning: cfg.policy not resolvable ({err}); stored unresolved", file=sys.stderr)
    return container


def policy_settings(cfg):
    if not cfg:
        return {}, {}, 8
    policy = cfg.get("policy", {}) or {}
    model = policy.get("model", {}) if isinstance(policy.get("model"), dict) else {}
    n_groups = policy.get("n_groups", model.get("n_groups", 8))
    settings = {}
    for name in ("horizon", "n_obs_steps", "n_action_steps", "n_latency_steps",
                 "num_inference_steps", "obs_as_global_cond", "obs_as_local_cond",
                 "pred_action_steps_only", "oa_step_convention"):
        value = policy.get(name, cfg.get(name))
        if value is not None:
            settings[name] = value
    scheduler = policy.get("noise_scheduler", {}) or {}
    return settings, scheduler, int(n_groups)


def unpickle_counters(payload):
    out = {}
    pickles = payload.get("pickles", {}) if isinstance(payload, dict) else {}
    for name in ("global_step", "epoch"):
        if name in pickles:
            try:
                out[name] = dill.loads(pickles[name])
            except Exception as err:
                print(f"warning: could not read {name}: {err}", file=sys.stderr)
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="reference workspace checkpoint (*.ckpt)")
    parser.add_argument("out", help="output path without extension: writes OUT.safetensors and OUT.json")
    parser.add_argument("--state-dict", choices=["ema_model", "model"],
                        help="which state dict to export (default: ema_model, else model)")
    args = parser.parse_args()

    payload = load_payload(args.checkpoint)
    state_dict, which = pick_state_dict(payload, args.state_dict)
    tensors, dropped = dedupe(state_dict)
    normalizer = extract_normalizer(tensors)
    for key, t in tensors.items():
        if t.is_floating_point() and t.dtype != torch.float32:
            tensors[key] = t.to(torch.float32)

    cfg = resolved_cfg(payload)
    settings, scheduler, n_groups = policy_settings(cfg)
    unet = infer_unet_config(tensors, n_groups)
    declared = (cfg or {}).get("policy", {}).get("model", {})
    if isinstance(declared, dict):
        for name in ("input_dim", "global_cond_dim", "diffusion_step_embed_dim", "kernel_size",
                     "cond_predict_scale", "down_dims"):
            if name in declared and declared[name] is not None and declared[name] != unet[name]:
                print(f"warning: cfg says {name}={declared[name]}, weights say {unet[name]}",
                      file=sys.stderr)

    sidecar = {
        "format": SIDECAR_FORMAT,
        "source": {"checkpoint": os.path.basename(args.checkpoint), "state_dict": which,
                   **unpickle_counters(payload)},
        "unet_prefix": UNET_PREFIX,
        "key_naming": "original",
        "unet": unet,
        "normalizer": normalizer,
        "policy": settings,
        "noise_scheduler": scheduler,
        "dropped_aliases": dropped,
        "reference_cfg": cfg,
    }

    out_dir = os.path.dirname(os.path.abspath(args.out))
    os.makedirs(out_dir, exist_ok=True)
    weights_path, sidecar_path = args.out + ".safetensors", args.out + ".json"
    save_file(tensors, weights_path, metadata={"format": "pt", "source": sidecar["source"]["checkpoint"]})
    with open(sidecar_path, "w") as f:
        json.dump(sidecar, f, indent=1, default=str)
    n_unet = sum(k.startswith(UNET_PREFIX) for k in tensors)
    print(f"{weights_path}: {len(tensors)} tensors ({n_unet} U-Net, from {which}); "
          f"{len(dropped)} aliases dropped; normalizer fields {sorted(normalizer)}")
    print(f"{sidecar_path}: unet {unet}")


if __name__ == "__main__":
    main()
