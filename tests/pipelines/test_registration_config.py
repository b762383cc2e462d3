"""The read-out knobs of ``register`` (RegistrationConfig) and the shipped training configs."""

from __future__ import annotations

import dataclasses

import pytest

from diffreg_plugin.pipelines.registration import TASKS, RegistrationConfig, load_pipeline


def test_from_mapping_takes_the_known_fields_and_checks_them():
    cfg = RegistrationConfig.from_mapping({"threshold": 0.2, "iterations": 600, "lr": 1e-3})
    assert cfg.threshold == 0.2 and cfg.steps == RegistrationConfig().steps
    with pytest.raises(ValueError, match="nonrigid_combine"):
        RegistrationConfig(nonrigid_combine="all")
    with pytest.raises(ValueError, match="ransac_tau"):
        RegistrationConfig.from_mapping({"ransac_tau": 0.0})
    with pytest.raises(ValueError, match="did you mean 'threshold'"):
        RegistrationConfig().replace(tresh=0.1)  # strict keys, as every config
    with pytest.raises(ValueError, match="steps"):
        RegistrationConfig(steps=0)


@pytest.mark.parametrize("task", TASKS)
def test_shipped_pipeline_reads_its_knobs_from_the_training_config(task):
    modules, cfg, metadata = load_pipeline(task)
    trained = metadata["config"]
    for field in dataclasses.fields(RegistrationConfig):
        value = trained.get(field.name, field.default)
        assert getattr(cfg, field.name) == (tuple(value) if isinstance(value, list) else value)
    assert {"host", "head"} <= set(modules)


def test_the_benchmark_config_gives_the_same_knobs():
    from diffreg_plugin.bench.runners import registration3d as r3d

    for task in TASKS:
        _, bench_cfg, _ = r3d.load_models(task)
        assert bench_cfg.readout() == load_pipeline(task)[1]
