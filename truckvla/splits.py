"""Scenario-disjoint splits and the data-efficiency budget subsets.

Every split is over scenarios, never windows, so no scenario contributes to two sides. Draws are
seeded from (seed, corpus) and (seed, source, budget, draw) so adding a budget never reshuffles
another.
"""

from __future__ import annotations

import zlib
from collections import defaultdict
from collections.abc import Iterable

import numpy as np

from truckvla.config import SplitConfig

TRAINING_CORPORA = ("car", "targeted", "general")
TEST_CORPUS = "test"


def _rng(*keys: int | str) -> np.random.Generator:
    return np.random.default_rng([k if isinstance(k, int) else zlib.crc32(k.encode()) for k in keys])


def make_splits(scenarios: Iterable[tuple[str, str, str]], cfg: SplitConfig) -> dict:
    """scenarios: (scenario_id, corpus, family) triples -> the split manifest (JSON-ready)."""
    by_corpus: dict[str, dict[str, list[str]]] = defaultdict(lambda: defaultdict(list))
    owner: dict[str, str] = {}
    for scenario_id, corpus, family in scenarios:
        if owner.setdefault(scenario_id, corpus) != corpus:
            raise ValueError(f"scenario {scenario_id} appears in corpora {owner[scenario_id]} and {corpus}; "
                             "scenario ids must be unique across corpora")
        if scenario_id not in by_corpus[corpus][family]:
            by_corpus[corpus][family].append(scenario_id)

    corpora = {}
    for corpus in TRAINING_CORPORA:
        train, val = [], []
        for family, ids in sorted(by_corpus.get(corpus, {}).items()):
            ids = sorted(ids)
            order = _rng(cfg.seed, corpus, family).permutation(len(ids))
            n_val = max(1, round(cfg.val_fraction * len(ids))) if len(ids) >= 2 else 0
            val += [ids[i] for i in order[:n_val]]
            train += [ids[i] for i in order[n_val:]]
        corpora[corpus] = {"train": sorted(train), "val": sorted(val)}
    test = sorted(i for ids in by_corpus.get(TEST_CORPUS, {}).values() for i in ids)
    corpora[TEST_CORPUS] = {"test": test}

    budgets: dict[str, dict[str, list[list[str]]]] = {}
    for source in cfg.sources:
        if source not in TRAINING_CORPORA:
            raise ValueError(f"split.sources: {source!r} is not a training corpus {TRAINING_CORPORA}")
        pool = corpora[source]["train"]
        budgets[source] = {}
        for budget in cfg.budgets:
            if budget > len(pool):
                raise ValueError(f"split.budgets: {budget} scenarios requested from {source} but its train "
                                 f"split has {len(pool)}; lower the budget or synthesize/ingest more")
            budgets[source][str(budget)] = [
                sorted(pool[i] for i in _rng(cfg.seed, source, budget, draw).choice(len(pool), budget,
                                                                                     replace=False))
                for draw in range(cfg.draws)
            ]
    return {"seed": cfg.seed, "corpora": corpora, "budgets": budgets}


def check_disjoint(manifest: dict) -> None:
    """Raise if any scenario sits on two sides (train/val/test) of the manifest."""
    seen: dict[str, str] = {}
    for corpus, sides in manifest["corpora"].items():
        for side, ids in sides.items():
            for scenario_id in ids:
                where = f"{corpus}.{side}"
                if scenario_id in seen:
                    raise ValueError(f"scenario {scenario_id} is in both {seen[scenario_id]} and {where}")
                seen[scenario_id] = where
    for source, by_budget in manifest["budgets"].items():
        train = set(manifest["corpora"][source]["train"])
        for budget, draws in by_budget.items():
            for draw, ids in enumerate(draws):
                if not set(ids) <= train or len(set(ids)) != int(budget):
                    raise ValueError(f"budget subset {source}/{budget}/draw {draw} is not {budget} distinct "
                                     f"{source} train scenarios")
