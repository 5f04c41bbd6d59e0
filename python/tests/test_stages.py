"""The stages from Python: settings by name, errors named, datasets as numpy arrays."""

from __future__ import annotations

import logging

import numpy as np
import pytest

import disco


def test_play_returns_its_summary_and_the_dataset_reads_as_numpy(runs):
    summary = runs["summary"]
    assert summary["episodes"] == 6 and summary["heldout_episodes"] == 3
    data = disco.Dataset(summary["path"])
    assert data.num_episodes == summary["episodes"] and len(data) == summary["frames"]
    state = data["observation.state"]
    assert state.shape == (len(data), 8) and state.dtype == np.float32
    assert data["action"].shape == (len(data), 7)
    assert data.episodes[-1, 1] == len(data)
    assert data.segments.shape[1] == 4 and set(data.segments[:, 1]) <= set(range(len(data.segment_labels)))
    with pytest.raises(ValueError, match="no feature"):
        data["observation.smell"]


def test_a_misspelt_setting_is_named(runs, tmp_path):
    with pytest.raises(TypeError, match="'stepz' is not a setting"):
        disco.train_policy(runs["play"], tmp_path / "p", stepz=3)
    with pytest.raises(ValueError, match="episodes"):
        disco.evaluate(runs["policy"], "drawer_open", tmp_path / "e", episodes=0, progress=False)
    with pytest.raises(disco.DiscoError, match="lr"):
        disco.train_policy(runs["play"], tmp_path / "p", steps=1, lr=-1.0, progress=False)


def test_report_lines_reach_the_disco_logger(runs, tmp_path, caplog):
    with caplog.at_level(logging.INFO, logger="disco"):
        disco.evaluate(runs["policy"], "button_on", tmp_path / "e", episodes=1, horizon=8,
                       parallel_envs=1, progress=True)
    assert any("button_on" in r.getMessage() for r in caplog.records), caplog.text


def test_a_pipeline_config_is_checked_before_anything_runs(tmp_path):
    with pytest.raises(ValueError, match="parallel_envs"):
        disco.pipeline({"eval": {"parallel_envs": 0}}, tmp_path / "run")
    with pytest.raises(ValueError, match="missing.toml"):
        disco.pipeline(tmp_path / "missing.toml", tmp_path / "run")
    assert not (tmp_path / "run").exists()
