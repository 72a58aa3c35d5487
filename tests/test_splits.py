"""Scenario-disjoint splits and budget subsets."""

import pytest

from truckvla.config import SplitConfig
from truckvla.splits import check_disjoint, make_splits

CFG = SplitConfig(seed=3, val_fraction=0.2, budgets=(2, 10), draws=3, sources=("targeted", "general"))


def scenarios():
    rows = []
    corpora = [("car", ("general", "accident"), 10), ("targeted", ("accident", "construction"), 15),
               ("general", ("general",), 20), ("test", ("accident", "construction"), 4)]
    for corpus, families, n in corpora:
        for family in families:
            rows += [(f"{corpus}-{family}-{i:04d}", corpus, family) for i in range(n)]
    return rows


def test_splits_are_scenario_disjoint_and_cover_every_scenario():
    manifest = make_splits(scenarios(), CFG)
    check_disjoint(manifest)
    sides = [ids for sides in manifest["corpora"].values() for ids in sides.values()]
    assert sum(len(s) for s in sides) == len(scenarios())
    assert len(manifest["corpora"]["test"]["test"]) == 8
    # Validation is stratified by family: 20 % of each family's 15 targeted scenarios.
    val = manifest["corpora"]["targeted"]["val"]
    assert sum("accident" in s for s in val) == 3 and sum("construction" in s for s in val) == 3


def test_budget_draws_are_distinct_train_subsets_and_deterministic():
    a, b = make_splits(scenarios(), CFG), make_splits(scenarios(), CFG)
    assert a == b
    draws = a["budgets"]["targeted"]["10"]
    assert len(draws) == 3 and all(len(set(d)) == 10 for d in draws)
    assert len({tuple(d) for d in draws}) == 3
    assert set(draws[0]) <= set(a["corpora"]["targeted"]["train"])


def test_a_different_seed_gives_different_draws():
    other = make_splits(scenarios(), SplitConfig(**{**CFG.__dict__, "seed": 4}))
    assert other["budgets"]["general"]["10"] != make_splits(scenarios(), CFG)["budgets"]["general"]["10"]


def test_check_disjoint_catches_a_leak():
    manifest = make_splits(scenarios(), CFG)
    manifest["corpora"]["targeted"]["val"].append(manifest["corpora"]["test"]["test"][0])
    with pytest.raises(ValueError, match="is in both"):
        check_disjoint(manifest)


def test_budget_larger_than_the_train_split_is_refused_with_the_key():
    with pytest.raises(ValueError, match="split.budgets: 200 scenarios requested from targeted"):
        make_splits(scenarios(), SplitConfig(**{**CFG.__dict__, "budgets": (200,)}))


def test_a_scenario_id_in_two_corpora_is_refused():
    rows = scenarios() + [("car-general-0000", "targeted", "general")]
    with pytest.raises(ValueError, match="appears in corpora"):
        make_splits(rows, CFG)
