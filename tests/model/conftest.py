"""Fixtures for the model tests: the calibrated parameters from configs/stage.toml."""

from __future__ import annotations

import pytest

from sim_device.model.params import ChainParams, StageParams, load_model_params


@pytest.fixture(scope="session")
def model_params() -> tuple[StageParams, ChainParams]:
    return load_model_params()


@pytest.fixture(scope="session")
def stage(model_params: tuple[StageParams, ChainParams]) -> StageParams:
    return model_params[0]


@pytest.fixture(scope="session")
def chain(model_params: tuple[StageParams, ChainParams]) -> ChainParams:
    return model_params[1]
