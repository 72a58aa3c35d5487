"""The shared training loop: schedule, deterministic batches, learning, selection, resume, bad input."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from truckvla.actions import actions_to_trajectory
from truckvla.config import ExpertConfig, TrainConfig
from truckvla.contexts import TensorContexts
from truckvla.datasets import window_set_from_rows
from truckvla.expert import ActionExpert, CheckpointError, load_expert
from truckvla.loop import NonFiniteLossError, batch_indices, lr_factor
from truckvla.training import train_expert, validate

EXPERT = ExpertConfig(d_model=32, n_layers=1, n_heads=4, ffn_mult=2, n_fourier=4, sample_steps=10)
TRAIN = TrainConfig(
    steps=40,
    batch_size=16,
    lr=3e-3,
    weight_decay=0.01,
    warmup_steps=4,
    min_lr_ratio=0.1,
    grad_clip=1.0,
    tau_beta=1.5,
    val_every=10,
    val_max_windows=0,
    val_samples=1,
    checkpoint_every=10,
    seed=0,
    val_seed=1,
    threads=1,
)


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tiny models (tests/conftest.py)


def synthetic(n: int = 96, seed: int = 0):
    """Windows driven at constant (accel, curvature) with v0 in 8..24 m/s; the context tokens carry
    (a, k, v0) plus noise, so a model that reads its context can predict the future."""
    g = torch.Generator().manual_seed(seed)
    v0 = 8 + 16 * torch.rand(n, generator=g)
    a = 0.6 * torch.randn(n, generator=g)
    k = 0.004 * torch.randn(n, generator=g)
    norm = torch.stack(((a - 0.0290) / 0.6810, (k - 0.000269) / 0.02615), -1)
    future = actions_to_trajectory(norm[:, None, :].expand(n, 64, 2).contiguous(), v0)
    t = torch.arange(-15, 1) * 0.1
    history = torch.stack((v0[:, None] * t, torch.zeros(n, 16), torch.zeros(n, 16)), -1)
    rows = [
        {
            "window_id": f"w{i:03d}",
            "scenario_id": f"s{i // 4:02d}",
            "corpus": "c",
            "family": "general",
            "vehicle": "truck",
            "t0": 0.0,
            "history": history[i].flatten().tolist(),
            "future": future[i].flatten().tolist(),
        }
        for i in range(n)
    ]
    windows = window_set_from_rows(rows)
    features = torch.stack((a, k * 100, (v0 - 16) / 8), -1)
    tokens = torch.randn(n, 6, 8, generator=g) * 0.1
    tokens[:, :, :3] += features[:, None, :]
    return windows, TensorContexts(windows.window_ids, tokens)


@pytest.fixture(scope="module")
def task():
    windows, contexts = synthetic()
    return windows.subset(range(80)), windows.subset(range(80, 96)), contexts


def new_expert(seed: int = 0) -> ActionExpert:
    torch.manual_seed(seed)
    return ActionExpert(EXPERT, 8)


def params_equal(a: ActionExpert, b: ActionExpert) -> bool:
    return all(
        torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True)
    )


def test_warmup_then_cosine_schedule():
    cfg = dataclasses.replace(TRAIN, steps=100, warmup_steps=10, min_lr_ratio=0.1)
    assert lr_factor(0, cfg) == pytest.approx(0.1) and lr_factor(9, cfg) == pytest.approx(1.0)
    assert lr_factor(10, cfg) == pytest.approx(1.0)
    assert lr_factor(55, cfg) == pytest.approx(0.55)
    assert lr_factor(100, cfg) == pytest.approx(0.1)
    values = [lr_factor(s, cfg) for s in range(10, 100)]
    assert all(a >= b for a, b in zip(values, values[1:], strict=False))


def test_batches_are_seeded_and_every_epoch_is_a_permutation():
    n, b = 10, 4
    stream = torch.cat([batch_indices(s, n, b, seed=3) for s in range(5)])  # 20 = two epochs
    assert sorted(stream[:10].tolist()) == list(range(10)) and sorted(stream[10:].tolist()) == list(range(10))
    assert torch.equal(batch_indices(3, n, b, 3), batch_indices(3, n, b, 3))
    assert not torch.equal(torch.cat([batch_indices(s, n, b, 4) for s in range(5)]), stream)


def test_training_lowers_the_loss_and_the_validation_ade_and_keeps_the_best_checkpoint(task, tmp_path):
    train, val, contexts = task
    e = new_expert()
    logged = []
    result = train_expert(
        e,
        train,
        val,
        contexts,
        TRAIN,
        tmp_path / "out",
        progress=False,
        log=lambda m, s: logged.append((s, m)),
    )
    losses = result.losses
    assert len(losses) == TRAIN.steps
    assert sum(losses[-10:]) / 10 < 0.5 * sum(losses[:5]) / 5
    ades = [h["ade@6.4s"] for h in result.history]
    assert [h["step"] for h in result.history] == [0, 10, 20, 30, 40]
    assert min(ades[1:]) < 0.5 * ades[0]
    assert (
        result.best_val["ade@6.4s"] == min(ades)
        and result.best_step == result.history[ades.index(min(ades))]["step"]
    )
    # the selected weights are in the expert and on disk; their validation reproduces exactly
    assert validate(e, val, contexts, TRAIN.val_seed) == result.best_val
    loaded, meta = load_expert(tmp_path / "out")
    assert params_equal(loaded, e) and meta["best_step"] == result.best_step and meta["train"]["steps"] == 40
    assert {"train/fm_loss", "train/lr", "train/grad_norm"} <= set(logged[1][1])
    assert sum("val/ade@6.4s" in m for _, m in logged) == 5


def test_val_early_adds_validations_before_the_first_val_every(task, tmp_path):
    train, val, contexts = task
    cfg = dataclasses.replace(TRAIN, steps=20, val_early=(3, 6))
    result = train_expert(new_expert(), train, val, contexts, cfg, tmp_path / "out", progress=False)
    assert [h["step"] for h in result.history] == [0, 3, 6, 10, 20]
    with pytest.raises(ValueError, match=r"val_early: steps must lie in \(0, steps=20\), got \[0, 20\]"):
        dataclasses.replace(TRAIN, steps=20, val_early=(0, 5, 20))


def test_validation_is_deterministic_and_the_same_for_equal_weights(task):
    train, val, contexts = task
    a, b = new_expert(1), new_expert(1)
    assert validate(a, val, contexts, 7) == validate(b, val, contexts, 7)
    assert validate(a, val, contexts, 7) != validate(a, val, contexts, 8)
    # more noise draws per window (averaged): still deterministic
    assert validate(a, val, contexts, 7, samples=3) == validate(b, val, contexts, 7, samples=3)


@pytest.mark.parametrize("ema_decay", [0.0, 0.9])
def test_resuming_an_interrupted_run_gives_the_same_final_weights(task, tmp_path, ema_decay):
    train, val, contexts = task
    cfg = dataclasses.replace(TRAIN, steps=24, val_every=8, checkpoint_every=5, ema_decay=ema_decay)
    whole = new_expert()
    r_whole = train_expert(whole, train, val, contexts, cfg, tmp_path / "a", progress=False)

    part = new_expert()
    first = train_expert(
        part,
        train,
        val,
        contexts,
        cfg,
        tmp_path / "b",
        work_dir=tmp_path / "work",
        progress=False,
        stop_after=13,
    )
    assert first.checkpoint is None and len(first.losses) == 13
    assert json.loads((tmp_path / "work" / "last.json").read_text())["step"] == 13
    resumed = new_expert()  # a fresh process: same init, then the checkpoint
    r_resumed = train_expert(
        resumed, train, val, contexts, cfg, tmp_path / "b", work_dir=tmp_path / "work", progress=False
    )
    assert r_resumed.resumed_from == 13
    assert params_equal(resumed, whole)
    assert r_resumed.losses == r_whole.losses and r_resumed.history == r_whole.history
    assert r_resumed.best_step == r_whole.best_step

    # a leftover checkpoint of another run (here: another seed) is not resumed from
    other = new_expert()
    r_other = train_expert(
        other,
        train,
        val,
        contexts,
        dataclasses.replace(cfg, seed=9),
        tmp_path / "c",
        work_dir=tmp_path / "work",
        progress=False,
    )
    assert r_other.resumed_from is None


def test_a_checkpoint_written_by_other_code_is_not_resumed(task, tmp_path, monkeypatch):
    import truckvla.training as training

    train, val, contexts = task
    cfg = dataclasses.replace(TRAIN, steps=24, val_every=8, checkpoint_every=5)
    train_expert(new_expert(), train, val, contexts, cfg, tmp_path / "b", work_dir=tmp_path / "work",
                 progress=False, stop_after=13)
    monkeypatch.setattr(training, "code_fingerprint", lambda: "another version of the package")
    result = train_expert(new_expert(), train, val, contexts, cfg, tmp_path / "b", work_dir=tmp_path / "work",
                          progress=False)
    assert result.resumed_from is None and len(result.losses) == 24


def test_a_non_finite_loss_stops_with_step_and_batch_ids_and_keeps_the_last_good_checkpoint(task, tmp_path):
    train, val, contexts = task
    bad = dataclasses.replace(train, actions=train.actions.clone())
    bad.actions[37, 5, 0] = float("nan")
    cfg = dataclasses.replace(TRAIN, steps=40, checkpoint_every=2)
    bad_steps = [
        s for s in range(40) if 37 in batch_indices(s, len(train), cfg.batch_size, cfg.seed).tolist()
    ]
    with pytest.raises(NonFiniteLossError) as info:
        train_expert(
            new_expert(),
            bad,
            val,
            contexts,
            cfg,
            tmp_path / "out",
            work_dir=tmp_path / "work",
            progress=False,
        )
    err = info.value
    assert err.step == bad_steps[0] and "w037" in err.window_ids and len(err.window_ids) == cfg.batch_size
    assert f"step {bad_steps[0]}" in str(err) and "w037" in str(err)
    last = json.loads((tmp_path / "work" / "last.json").read_text())
    assert last["step"] == bad_steps[0] and err.checkpoint == tmp_path / "work" / "last.safetensors"
    from safetensors.torch import load_file

    assert all(torch.isfinite(t).all() for t in load_file(str(err.checkpoint)).values())
    assert not (tmp_path / "out" / "model.safetensors").exists()


def test_contexts_of_another_width_are_refused(task, tmp_path):
    train, val, _ = task
    wrong = TensorContexts(list(train.window_ids + val.window_ids), torch.zeros(96, 6, 9))
    with pytest.raises(
        CheckpointError, match=r"context tokens are \[6, 9\] but the expert projects context width 8"
    ):
        train_expert(new_expert(), train, val, wrong, TRAIN, tmp_path, progress=False)


def test_window_sets_select_by_scenario_and_spread_evenly(task):
    train, _, _ = task  # 20 scenarios x 4 windows
    picked = train.spread(10)
    counts = {s: picked.scenario_ids.count(s) for s in set(picked.scenario_ids)}
    assert len(picked) == 10 and set(counts.values()) == {1}  # one per scenario before any gets a second
    assert len(train.spread(30)) == 30 and max(train.spread(30).scenario_ids.count(s) for s in counts) == 2
    assert train.spread(0) is train and train.spread(1000) is train
    sub = train.of_scenarios(["s01", "s03"])
    assert sub.window_ids == ("w004", "w005", "w006", "w007", "w012", "w013", "w014", "w015")
    # targets decode back onto the logged future: x* = T(Y*, v0) and D(x*, v0) ~ Y*
    err = (actions_to_trajectory(sub.actions, sub.v0)[..., :2] - sub.future[..., :2]).norm(dim=-1)
    assert float(err.max()) < 0.05


def test_an_exponential_moving_average_is_what_gets_validated_and_kept(task, tmp_path):
    train, val, contexts = task
    cfg = dataclasses.replace(TRAIN, steps=20, val_every=10, ema_decay=0.9)
    plain, averaged = new_expert(), new_expert()
    r_plain = train_expert(
        plain, train, val, contexts, dataclasses.replace(cfg, ema_decay=0.0), tmp_path / "p", progress=False
    )
    r_ema = train_expert(averaged, train, val, contexts, cfg, tmp_path / "e", progress=False)
    assert r_ema.losses == r_plain.losses  # the same optimization; only what is evaluated differs
    assert r_ema.history[0] == r_plain.history[0] and r_ema.history[1:] != r_plain.history[1:]
    assert validate(averaged, val, contexts, cfg.val_seed) == r_ema.best_val


def test_without_images_zeroes_every_token_but_the_history_span():
    from truckvla.contexts import Preloaded, WithoutImages

    windows, contexts = synthetic(8)
    blind = WithoutImages(contexts, 2)
    ids = list(windows.window_ids[:3])
    z, full = blind.get(ids), contexts.get(ids)
    assert torch.equal(z[:, -2:], full[:, -2:]) and not z[:, :-2].any()
    assert full[:, :-2].any()  # the source is untouched
    assert torch.equal(Preloaded(blind, ids).get(ids[::-1]), z.flip(0))
    with pytest.raises(ValueError, match="does not fit"):
        WithoutImages(contexts, 6)


def test_a_set_too_large_to_preload_is_read_per_batch_with_the_next_batch_prefetched(task, tmp_path,
                                                                                  monkeypatch):
    """The same run, its contexts read per batch (the next one on a background thread) instead of held
    in memory: the same losses, selection and weights, and every training batch after the first came
    from a prefetch."""
    import truckvla.contexts as contexts_module

    train, val, contexts = task
    cfg = dataclasses.replace(TRAIN, steps=12, val_every=6)
    held = train_expert(e_held := new_expert(), train, val, contexts, cfg, tmp_path / "held", progress=False)

    served = {"prefetched": 0, "read": 0}
    original_read, original_getitem = contexts_module.Preloaded._read, contexts_module.Preloaded.__getitem__

    def counting_getitem(self, rows):
        if self.tokens is None and self.window_ids == list(train.window_ids):
            hit = self._next is not None and self._next[0] == rows.tolist()
            served["prefetched" if hit else "read"] += 1
        return original_getitem(self, rows)

    monkeypatch.setattr(contexts_module, "PRELOAD_MAX_BYTES", 0)
    monkeypatch.setattr(contexts_module.Preloaded, "__getitem__", counting_getitem)
    monkeypatch.setattr(contexts_module.Preloaded, "_read", original_read)
    streamed = train_expert(e_streamed := new_expert(), train, val, contexts, cfg, tmp_path / "streamed",
                            progress=False)
    assert streamed.losses == held.losses and streamed.history == held.history
    assert params_equal(e_streamed, e_held)
    assert served == {"prefetched": cfg.steps - 1, "read": 1}
