"""The report's figures (matplotlib PNGs: `dvc plots` HTML would load vega from a CDN)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pyarrow.compute as pc  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402
from safetensors import safe_open  # noqa: E402

from stages.lib import paths
from stages.lib.catalog import BASE, SFT_TARGETED, made_by, of_kind, trajectory_style  # noqa: E402

# A sweep source is drawn in the colour of the full-corpus SFT model trained from Base on it.
SOURCE_MODEL = {m.corpus: m for m in made_by("sft") if m.init == BASE.name and not m.blind}
COLORS = {source: m.colour for source, m in SOURCE_MODEL.items()}


def data_sweep_figure(path: Path, curves: dict, full: dict, base: tuple[float, float]) -> None:
    """ADE@6.4s vs training scenarios. curves: {source: [(budget, mean, std over draws, draws)]};
    full: {source: (scenarios, mean, std over seeds)}; base: (mean, std) of Base."""
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    for source, points in curves.items():
        x = np.array([b for b, *_ in points], dtype=float)
        mean = np.array([m for _, m, _, _ in points])
        std = np.nan_to_num(np.array([s for _, _, s, _ in points]))
        ax.plot(x, mean, "o-", color=COLORS.get(source), label=f"{source} subsets (mean of draws)")
        ax.fill_between(x, mean - std, mean + std, color=COLORS.get(source), alpha=0.2)
    for source, (n, mean, std) in full.items():
        ax.errorbar(
            [n],
            [mean],
            yerr=[std],
            fmt="s",
            ms=8,
            mfc="white",
            color=COLORS.get(source),
            label=f"full {source} SFT ({n} scenarios)",
        )
    ax.axhline(base[0], ls="--", color=BASE.colour, label=f"{BASE.label} (car-trained)")
    ax.set_xscale("log")
    ticks = sorted({b for points in curves.values() for b, *_ in points})  # the full sizes are in the legend
    ax.set_xticks(ticks, [str(t) for t in ticks])
    ax.minorticks_off()
    ax.set_xlabel("training scenarios")
    ax.set_ylabel("test ADE@6.4s (m)")
    ax.set_title("Data efficiency: targeted vs general truck supervision")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def front_images(images_parquet: Path, image_ids: list[str]) -> dict[str, np.ndarray]:
    """RGB frames of these image ids from the ingest image store."""
    table = pq.read_table(images_parquet, filters=pc.field("image_id").isin(image_ids))
    out = {}
    for image_id, jpeg in zip(
        table.column("image_id").to_pylist(), table.column("jpeg").to_pylist(), strict=True
    ):
        bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        out[image_id] = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    return out


def qualitative_figure(path: Path, panels: list[dict]) -> None:
    """One row per window: its front camera frame at t0 and a bird's-eye view (forward up, left left)
    of the history and the logged and predicted futures. panels: [{"title", "image" (RGB or None),
    "history" [16, 3], "trajectories": {"logged" or a catalog model name: [64, 3]}}]."""
    fig, axes = plt.subplots(
        len(panels),
        2,
        figsize=(9, 3.2 * len(panels)),
        dpi=110,
        squeeze=False,
        gridspec_kw={"width_ratios": [4, 3]},
    )
    for (cam, bev), panel in zip(axes, panels, strict=True):
        if panel["image"] is not None:
            cam.imshow(panel["image"])
        cam.set_title(panel["title"], fontsize=8)
        cam.axis("off")
        hist = panel["history"]
        bev.plot(-hist[:, 1], hist[:, 0], color="gray", lw=2, label="history")
        for key, traj in panel["trajectories"].items():
            label, color = trajectory_style(key)
            bev.plot(-traj[:, 1], traj[:, 0], color=color, lw=1.8 if key == "logged" else 1.3, label=label)
        lateral = max(
            8.0, 1.2 * max(float(np.abs(t[:, 1]).max()) for t in [hist, *panel["trajectories"].values()])
        )
        bev.set_xlim(-lateral, lateral)  # not to scale: 6.4 s at highway speed is far longer than wide
        bev.set_xlabel("lateral (m, left <-)", fontsize=7)
        bev.set_ylabel("forward (m)", fontsize=7)
        bev.grid(alpha=0.3)
        bev.legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _spread(n: int, k: int) -> list[int]:
    return sorted({int(i * n / k) for i in range(min(n, k))})


def write_figures(
    out: Path,
    metrics: dict,
    curves: dict,
    corpus_sizes: dict[str, int],
    n_windows: int,
    eval_dir: Path = paths.EVAL,
    windows_dir: Path = paths.WINDOWS_DIR,
) -> None:
    """data_sweep.png and qualitative.png from the eval and sweep results."""
    methods = metrics["methods"]
    ade = {m: methods[m]["k1"]["ade@6.4s"] for m in methods}
    full = {
        s: (corpus_sizes[s], ade[m.name]["mean"], ade[m.name]["std"]) for s, m in SOURCE_MODEL.items()
    }
    data_sweep_figure(out / "data_sweep.png", curves, full, (ade[BASE.name]["mean"], ade[BASE.name]["std"]))

    with safe_open(str(eval_dir / "trajectories.safetensors"), "pt") as f:
        window_ids = json.loads(f.metadata()["window_ids"])
        keys = (BASE.name, SFT_TARGETED.name, *(m.name for m in of_kind("fvs")))  # both: no choice on test
        picks = _spread(len(window_ids), n_windows)
        predicted = {key: f.get_tensor(key)[picks].numpy() for key in keys}
    chosen = [window_ids[i] for i in picks]
    rows = pq.read_table(
        windows_dir / "windows.parquet",
        columns=["window_id", "history", "future", "image_ids"],
        filters=pc.field("window_id").isin(chosen),
    ).to_pylist()
    rows = {r["window_id"]: r for r in rows}
    front = {w: [i for i in rows[w]["image_ids"] if "/front_wide/" in i][-1:] for w in chosen}
    images = front_images(windows_dir / "images" / "test.parquet", [i for ids in front.values() for i in ids])
    panels = []
    for j, w in enumerate(chosen):
        trajectories = {"logged": np.asarray(rows[w]["future"]).reshape(-1, 3)}
        trajectories.update({key: predicted[key][j] for key in keys})
        panels.append(
            {
                "title": f"{w} (front wide camera at t0)",
                "image": images.get(front[w][0]) if front[w] else None,
                "history": np.asarray(rows[w]["history"]).reshape(-1, 3),
                "trajectories": trajectories,
            }
        )
    qualitative_figure(out / "qualitative.png", panels)
