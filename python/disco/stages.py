"""The stages of the method, callable from Python with the command line's settings.

Each function starts from the stage's defaults (the library's spec constructor, the same
defaults as the command's flags), sets what it is given, and runs the stage in Rust with the
GIL released. Settings are given by their spec field names, flat: a field of a nested part
of the spec (``steps`` of the training schedule, ``episodes`` of the rollouts) is named
alone, as long as the name is unambiguous; a misspelt name raises ``TypeError`` listing the
valid ones. Progress appears as tqdm bars when tqdm is installed (see ``disco.progress``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from . import _disco, gym_loop
from ._disco import DiscoError
from .dataset import write_dataset
from .policy import DynaGuide, Policy, guide_settings
from .progress import reporting


def _paths(value: Any) -> Any:
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, (list, tuple)):
        return [_paths(v) for v in value]
    if isinstance(value, Mapping):
        return {k: _paths(v) for k, v in value.items()}
    return value


def _settle(stage: str, spec: dict, settings: Mapping[str, Any]) -> dict:
    """``spec`` with ``settings`` set, each by its field name at the top level or, if not
    there, in the one nested table that has it."""
    for key, value in settings.items():
        value = _paths(value)
        if key in spec:
            spec[key] = value
            continue
        owners = [k for k, v in spec.items() if isinstance(v, dict) and key in v]
        if len(owners) != 1:
            valid = sorted(
                {k for k in spec} | {n for v in spec.values() if isinstance(v, dict) for n in v}
            )
            why = "is ambiguous between " + ", ".join(owners) if owners else "is not a setting"
            raise TypeError(f"{stage}: {key!r} {why}; the settings are {', '.join(valid)}")
        spec[owners[0]][key] = value
    return spec


def _run(stage: str, settings: Mapping[str, Any], progress: bool) -> Any:
    spec = _settle(stage, json.loads(_disco.default_spec(stage)), settings)
    with reporting(progress):
        return json.loads(_disco.run_stage(stage, json.dumps(spec)))


def _steering(guide: Mapping[str, Any] | None) -> dict[str, Any]:
    """The ``steering`` setting for ``guide`` (none: the spec's default, unguided)."""
    if guide is None:
        return {}
    return {"steering": json.loads(_disco.steering_spec(guide_settings(**guide)))}


def play(out: str | os.PathLike, *, progress: bool = True, **settings) -> dict:
    """Writes a play dataset (scripted skills, labelled segments, a held-out split and goal
    examples) to ``out``; ``disco play``'s settings: ``episodes`` (400), ``seed``,
    ``heldout`` (0.2), ``goal_examples`` (20), ``skills_per_episode``, ``overwrite``.
    Returns the dataset's summary."""
    return _run("play", {"out": out, **settings}, progress)


def train_policy(data, out, *, progress: bool = True, **settings) -> None:
    """Trains a diffusion policy on the dataset ``data`` into the run directory ``out``
    (``disco train policy``); resumes from its last checkpoint when ``resume=True``."""
    _run("train_policy", {"data": data, "out": out, **settings}, progress)


def train_dynamics(data, out, *, progress: bool = True, **settings) -> None:
    """Trains DynaGuide's latent dynamics model on ``data`` into ``out``
    (``disco train dynamics``)."""
    _run("train_dynamics", {"data": data, "out": out, **settings}, progress)


def collect(
    policy,
    task: str,
    out,
    *,
    guide: Mapping[str, Any] | None = None,
    env: Any = None,
    progress: bool = True,
    **settings,
) -> dict | None:
    """Rolls out the teacher: ``policy`` on ``task`` (steered by DynaGuide when ``guide`` is
    given: a dict of :class:`disco.DynaGuide`'s settings, ``dynamics`` and ``examples``
    first), full episodes, the rollouts ``selection`` keeps written as a dataset to ``out``
    (``disco collect``).

    With ``env`` (a gymnasium environment, a callable making one, or a vector environment)
    the teacher runs there instead of on the playtable: ``episodes`` (100) full episodes of
    ``horizon`` (400) steps seeded by ``seed`` (0), the strict successes
    (``info["is_success"]``) kept up to ``after_success`` (8) steps past success, as
    ``disco collect --select strict``. Returns what was kept."""
    if env is None:
        settings = {"policy": policy, "task": task, "out": out, **_steering(guide), **settings}
        _run("collect", settings, progress)
        return None
    return _collect_gym(policy, task, out, guide, env, **settings)


def _policy_for(policy, task: str, guide: Mapping[str, Any] | None, env: Any):
    if not isinstance(policy, (str, os.PathLike)):
        return policy
    if guide is None:
        return Policy.load(policy, env=env)
    return DynaGuide(policy, task=task, env=env, **guide)


def _collect_gym(policy, task, out, guide, env, *, episodes=100, horizon=400, seed=0, after_success=8, overwrite=False):
    env = _instance(env)
    actor = _policy_for(policy, task, guide, env)
    rollouts = gym_loop.run(actor, env, episodes=episodes, seed=seed, horizon=horizon,
                            after_success=after_success, record=True)
    kept = [r for r in rollouts if r.success]
    if not kept:
        raise DiscoError(f"{out}: none of the {episodes} teacher rollouts on {task} succeeded; nothing to distill")
    proprio = _proprio_dim(actor, env)
    rows = []
    for r in kept:
        frames = np.stack(r.frames)
        rows.append({
            "observation.state": frames[:, :proprio],
            "observation.environment_state": frames[:, proprio:],
            "action": np.stack(r.actions),
            "task": task,
        })
    # Every kept rollout trains the student: an empty held-out split.
    write_dataset(out, rows, heldout=[], overwrite=overwrite)
    summary = {
        "task": task,
        "policy": actor.label,
        "guided": actor.guided,
        "seed": seed,
        "rollouts": episodes,
        "kept": len(kept),
        "success_rate": sum(r.success for r in rollouts) / episodes,
        "outcomes": [r.outcome() for r in rollouts],
    }
    _write_json(Path(out) / "meta" / "disco_teacher.json", summary)
    return summary


def distill(data: str | os.PathLike | Sequence, out, *, progress: bool = True, **settings) -> None:
    """Trains the unguided student on one or several teacher datasets (``disco distill``)."""
    data = [data] if isinstance(data, (str, os.PathLike)) else list(data)
    _run("distill", {"data": data, "out": out, **settings}, progress)


def evaluate(
    policy,
    tasks: str | Sequence[str],
    out,
    *,
    guide: Mapping[str, Any] | None = None,
    env: Any = None,
    progress: bool = True,
    **settings,
) -> list[dict]:
    """Evaluates ``policy`` on ``tasks`` (``disco eval``): one cell per task × early-stop rule
    × seed, written under ``out`` (a directory, or a ``.json`` file for one cell); cells
    already there with the same settings are read back, not rerun. Returns every cell.

    With ``env`` (a gymnasium environment, a callable making one, or a vector environment)
    the cells run there: ``episodes`` (50) of at most ``horizon`` (400) steps per seed of
    ``seeds`` ([0]), judged by ``info["is_success"]``; one JSON per task and seed under
    ``out``, read back when its settings and the policy's weights are the same."""
    tasks = [tasks] if isinstance(tasks, str) else list(tasks)
    if env is not None:
        env = _instance(env)
        return [cell for t in tasks for cell in _evaluate_gym(policy, t, out, guide, env, **settings)]
    settings = {"policy": policy, "tasks": tasks, "out": out, **_steering(guide), **settings}
    return _run("evaluate", settings, progress)


def _evaluate_gym(policy, task, out, guide, env, *, episodes=50, horizon=400, seeds=(0,), overwrite=False):
    actor = _policy_for(policy, task, guide, env)
    cells = []
    for seed in seeds:
        path = Path(out) / f"{task}_seed{seed}.json"
        settings = {"task": task, "seed": seed, "episodes": episodes, "horizon": horizon,
                    "policy_digest": actor.digest, "label": actor.label}
        if path.exists() and not overwrite:
            cell = json.loads(path.read_text())
            if {k: cell.get(k) for k in settings} == settings:
                cells.append(cell)
                continue
        rollouts = gym_loop.run(actor, env, episodes=episodes, seed=seed, horizon=horizon)
        successes = [r.success for r in rollouts]
        cell = {
            "format": "disco-gym-cell/1",
            **settings,
            "policy": actor.checkpoint,
            "strict_success": float(np.mean(successes)),
            "outcomes": [r.outcome() for r in rollouts],
        }
        _write_json(path, cell)
        cells.append(cell)
    return cells


def _instance(env: Any) -> Any:
    """``env``, made first when it is a callable that makes one."""
    return env if hasattr(env, "step") else env()


def _proprio_dim(actor, env: Any) -> int:
    from .policy import _target

    _, proprio = _target(env)
    return proprio if proprio is not None else actor.obs_dim


def _write_json(path: Path, value: Any) -> None:
    """``value`` as JSON at ``path``, written to a temporary file and renamed into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(value, indent=2))
    os.replace(tmp, path)


def pipeline(
    config: str | os.PathLike | Mapping[str, Any],
    out: str | os.PathLike,
    *,
    shard: str | None = None,
    progress: bool = True,
) -> str | None:
    """Runs the whole method (``disco pipeline``): ``config`` is a TOML file or a dict of its
    keys (missing keys take the built-in default's values). Returns the report's markdown
    (None for a shard, which writes no report)."""
    config = os.fspath(config) if isinstance(config, (str, os.PathLike)) else _paths(dict(config))
    spec = {"config": config, "out": os.fspath(out), "shard": shard}
    with reporting(progress):
        return json.loads(_disco.run_stage("pipeline", json.dumps(spec)))["report"]
