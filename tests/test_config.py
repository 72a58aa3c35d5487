"""params.yaml loading: profiles resolve, and every kind of bad value names its key path."""

import copy
from pathlib import Path

import pytest
import yaml

from truckvla.config import ParamsError, load_params, params_from_dict

REPO = Path(__file__).resolve().parents[1]
RAW = yaml.safe_load((REPO / "params.yaml").read_text())


def raw():
    return copy.deepcopy(RAW)


@pytest.mark.parametrize("profile", ["smoke", "default", "paper"])
def test_every_profile_of_the_shipped_params_loads(profile):
    params = load_params(REPO / "params.yaml", profile=profile)
    assert params.profile == profile
    assert params.synth.targeted.total > 0 and params.synth.test.total > 0


def test_profile_overrides_merge_into_the_base_sections():
    default = load_params(REPO / "params.yaml", profile="default")
    smoke = load_params(REPO / "params.yaml", profile="smoke")
    assert default.synth.targeted.accident == 138 and default.synth.targeted.construction == 91
    assert default.synth.test.total == 26
    assert smoke.synth.targeted.total < default.synth.targeted.total
    # Keys the profile leaves alone keep the base value.
    assert smoke.synth.image_width == default.synth.image_width
    assert smoke.ingest == default.ingest


def test_the_profile_key_selects_the_active_profile():
    data = raw()
    data["profile"] = "smoke"
    assert params_from_dict(data).synth.duration_s == RAW["profiles"]["smoke"]["synth"]["duration_s"]


def test_ints_are_accepted_where_floats_are_expected():
    data = raw()
    data["synth"]["duration_s"] = 12
    assert params_from_dict(data, profile="default").synth.duration_s == 12.0


def test_tuples_come_back_as_tuples():
    params = params_from_dict(raw(), profile="default")
    assert params.split.budgets == (2, 10, 100, 200)
    assert params.ingest.window.frame_offsets_s == (-0.3, -0.2, -0.1, 0.0)


def _error(data, profile="default"):
    with pytest.raises(ParamsError) as info:
        params_from_dict(data, profile=profile)
    return str(info.value)


def test_unknown_key_is_named_with_its_path_and_the_known_keys():
    data = raw()
    data["synth"]["workrs"] = 2
    message = _error(data)
    assert "synth.workrs: unknown key" in message and "workers" in message


def test_missing_key_is_named_with_the_expected_type():
    data = raw()
    del data["ingest"]["window"]["future"]
    assert "ingest.window.future: missing (expected int)" in _error(data)


def test_wrong_type_names_key_expected_type_and_value():
    data = raw()
    data["split"]["draws"] = "three"
    message = _error(data)
    assert "split.draws" in message and "expected int" in message and "'three'" in message


def test_bool_is_not_an_int():
    data = raw()
    data["synth"]["workers"] = True
    assert "synth.workers: expected int" in _error(data)


def test_wrong_type_inside_a_list_names_the_index():
    data = raw()
    data["split"]["budgets"][1] = "ten"
    assert "split.budgets[1]" in _error(data)


def test_out_of_range_values_are_refused_with_the_key():
    data = raw()
    data["split"]["val_fraction"] = 1.5
    assert "split.val_fraction: must be in (0, 1)" in _error(data)
    data = raw()
    data["synth"]["targeted"]["accident"] = -1
    assert "synth.targeted.accident: must be >= 0" in _error(data)


@pytest.mark.parametrize("key, value, fixed", [("history", 12, 16), ("future", 80, 64)])
def test_window_lengths_that_contradict_the_time_base_are_refused_with_the_key(key, value, fixed):
    """The action space has truckvla.timebase's N_HISTORY / N_FUTURE poses; ingest.window must agree."""
    data = raw()
    data["ingest"]["window"][key] = value
    expected = (f"ingest.window.{key}: the action space has {fixed} poses here (truckvla.timebase), "
                f"got {value}")
    assert expected in _error(data)


def test_unknown_profile_and_bad_override_keys_are_refused():
    data = raw()
    data["profile"] = "fast"
    assert "profile: expected one of" in _error(data, profile=None)
    data = raw()
    data["profiles"]["smoke"]["synth"]["colour"] = 1
    assert "profiles.smoke.synth.colour: unknown key" in _error(data, profile="smoke")


def test_a_profile_cannot_move_the_ingest_sources_that_dvc_tracks():
    data = raw()
    data["profiles"]["smoke"]["ingest"] = {"sources": {"car": "elsewhere"}}
    assert "ingest.sources" in _error(data, profile="smoke")


def test_a_profile_cannot_move_the_accepted_logs_dir_that_dvc_tracks():
    data = raw()
    data["profiles"]["smoke"]["orchestration"] = {"retrain": {"accepted_dir": "elsewhere"}}
    message = _error(data, profile="smoke")
    assert "profiles.smoke.orchestration.retrain.accepted_dir: dvc.yaml reads" in message


@pytest.mark.parametrize("profile", ["smoke", "paper"])  # the active one and another
def test_no_profile_may_change_the_shards_that_dvc_builds_the_matrices_from(profile):
    data = raw()
    data["profiles"][profile]["shards"] = [0, 1, 2]
    message = _error(data, profile="smoke")
    assert f"profiles.{profile}.shards: dvc.yaml builds the synth and embed matrices from the base" in message


@pytest.mark.parametrize("shards", [[], [1, 2], [0, 2], [0, 0]])
def test_the_shards_must_be_0_to_n_minus_1(shards):
    data = raw()
    data["shards"] = shards
    assert "shards: must list 0, 1, ..., n-1" in _error(data)
    data["shards"] = [0, 1, 2]
    assert params_from_dict(data).shards == (0, 1, 2)


@pytest.mark.parametrize("profile", ["smoke", "default", "paper"])
def test_every_profile_must_list_every_section_that_dvc_tracks(profile):
    """dvc.yaml tracks profiles.${profile}.<section>; DVC refuses a params key that does not exist."""
    data = raw()
    del data["profiles"][profile]["fvs"]
    message = _error(data, profile="smoke")  # any profile missing a section is refused, active or not
    assert f"profiles.{profile}.fvs: missing; every profile lists every section (write `fvs: {{}}`" in message


def test_missing_or_malformed_file_is_named(tmp_path):
    with pytest.raises(ParamsError, match="not found"):
        load_params(tmp_path / "params.yaml")
    bad = tmp_path / "params.yaml"
    bad.write_text("synth: [unclosed\n")
    with pytest.raises(ParamsError, match="not valid YAML"):
        load_params(bad)
