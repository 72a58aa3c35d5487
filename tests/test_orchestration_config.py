"""params.yaml `orchestration:` loads into typed config, and every bad value names its key."""

import copy
from pathlib import Path

import pytest
import yaml

from truckvla.config import ParamsError, load_params, params_from_dict

REPO = Path(__file__).resolve().parents[1]
RAW = yaml.safe_load((REPO / "params.yaml").read_text())


def with_orchestration(**changes) -> dict:
    data = copy.deepcopy(RAW)
    for dotted, value in changes.items():
        section = data["orchestration"]
        *parents, key = dotted.split("__")
        for parent in parents:
            section = section[parent]
        if value is KeyError:
            del section[key]
        else:
            section[key] = value
    return data


def error(data) -> str:
    with pytest.raises(ParamsError) as info:
        params_from_dict(data, profile="smoke")
    return str(info.value)


def test_the_shipped_orchestration_section_loads_the_same_in_every_profile():
    smoke, default = (load_params(REPO / "params.yaml", profile=p).orchestration
                      for p in ("smoke", "default"))
    assert smoke == default
    assert default.task_runner in ("threads", "dask") and default.dask.n_workers >= 1
    assert len(default.retrain.cron.split()) == 5 and default.registry.alias == "champion"


@pytest.mark.parametrize(
    ("changes", "expected"),
    [
        ({"task_runner": "ray"}, "orchestration.task_runner: expected one of ['threads', 'dask'], got 'ray'"),
        ({"retries": -1}, "orchestration.retries: must be >= 0, got -1"),
        ({"retries": "two"}, "orchestration.retries: expected int, got str 'two'"),
        ({"max_workers": 0}, "orchestration.max_workers: must be > 0, got 0"),
        ({"dask__n_workers": 0}, "orchestration.dask.n_workers: must be > 0, got 0"),
        ({"dask__address": KeyError}, "orchestration.dask.address: missing (expected str)"),
        ({"retrain__cron": "every night"}, "orchestration.retrain.cron: expected five fields"),
        ({"retrain__quarantine_dir": "data/incoming"}, "accepted_dir and quarantine_dir must differ"),
        ({"registry__alias": ""}, "orchestration.registry.alias: must not be empty"),
        ({"workers": 3}, "orchestration.workers: unknown key"),
    ],
)
def test_bad_orchestration_values_are_refused_naming_the_key(changes, expected):
    assert expected in error(with_orchestration(**changes))


def test_a_params_file_without_the_section_is_refused():
    data = copy.deepcopy(RAW)
    del data["orchestration"]
    assert "orchestration: missing (expected OrchestrationConfig)" in error(data)
