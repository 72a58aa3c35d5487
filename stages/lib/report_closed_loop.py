"""The report's closed-loop part, from data/closed_loop: Table IV, the agreement of open-loop ADE,
non-reactive Truck-PDMS (data/score) and closed-loop Truck-PDMS, and every method's worst drive drawn
from its MCAP log."""

from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

from stages.lib import paths
from stages.lib.catalog import (  # noqa: E402
    CATALOG,
    CTRV,
    EXPERT_DRIVER,
    FVS_MLP,
    FVS_TRANSFORMER,
    REFERENCE_PLANNER,
    SFT_GENERAL,
    SFT_TARGETED,
    trajectory_style,
)
from stages.lib.common import StageError  # noqa: E402
from stages.lib.score_figure import draw_boxes, draw_scene, frame  # noqa: E402
from truckvla.logs.windows import interpolate_poses  # noqa: E402
from truckvla.scoring.summary import BOOTSTRAP, paired_difference, rank_correlation  # noqa: E402
from truckvla.scoring.windows import load_log  # noqa: E402
from truckvla.world.vehicles import footprint_boxes  # noqa: E402

CLOSED_LOOP = paths.CLOSED_LOOP
ADE = "ade@6.4s"
# (metrics key, column label, format, higher is better; None: not ranked)
TABLE4 = [
    ("pdms", "Truck-PDMS", ".3f", True),
    ("collision", "collision rate", ".2f", False),
    ("closed_intrusion_m2", "closed-region intrusion (m²)", ".1f", False),
    ("road_edge_m2", "road-edge intrusion (m²)", ".1f", False),
    ("device_strikes", "device strikes", ".2f", False),
    ("device_clearance_m", "min device clearance (m)", ".2f", True),
    ("progress_ratio", "progress / expert", ".3f", None),
    ("comfort_violations", "comfort violations (steps)", ".1f", False),
]
FAMILY_COLUMNS = ("pdms", "collision", "closed_intrusion_m2", "road_edge_m2")
# (name, x, y, sign of rho when the two agree): lower ADE is better, higher Truck-PDMS is
PAIRS = [
    ("ade_vs_open_loop_pdms", "ade", "open_loop_pdms", -1),
    ("ade_vs_closed_loop_pdms", "ade", "closed_loop_pdms", -1),
    ("open_loop_pdms_vs_closed_loop_pdms", "open_loop_pdms", "closed_loop_pdms", +1),
]
MEASURES = {"ade": "open-loop ADE@6.4s", "open_loop_pdms": "non-reactive Truck-PDMS",
            "closed_loop_pdms": "closed-loop Truck-PDMS"}
FOOTPRINT_EVERY_S = 1.0
WORST_KEYS = ("seed", "scenario_id", "family", "pdms", "collision", "closed_intrusion_m2", "road_edge_m2",
              "first_violation")
ACTOR_INSTANTS = 3  # the other actors drawn at the drive's start, middle and end


def read_closed_loop() -> tuple[dict, list[dict]]:
    """(metrics.json, per_scenario.parquet rows) of the closed_loop stage."""
    paths = (CLOSED_LOOP / "metrics.json", CLOSED_LOOP / "per_scenario.parquet")
    for path in paths:
        if not path.is_file():
            raise StageError(f"{path} not found: run the closed_loop stage first (dvc repro closed_loop)")
    return json.loads(paths[0].read_text()), pq.read_table(paths[1]).to_pylist()


BUILT_IN = (EXPERT_DRIVER, *(m.name for m in CATALOG))


def _label(method: str) -> str:
    if method == EXPERT_DRIVER:
        return "Expert driver (reference)"
    if method == REFERENCE_PLANNER:
        return "PDM-Closed-style planner (no foresight)"
    return trajectory_style(method)[0] if method in BUILT_IN else f"{method} (egodriver)"


def _style(method: str) -> tuple[str, str]:
    if method == EXPERT_DRIVER:
        return "Expert driver", "black"
    if method == REFERENCE_PLANNER:
        return "PDM-style planner", "tab:brown"
    return trajectory_style(method) if method in BUILT_IN else (f"{method} (egodriver)", "tab:gray")


def _ordered(methods: dict) -> list[str]:
    """The expert first, then the catalog's order, then the external drivers (closed_loop.drivers) as
    given."""
    return [m for m in BUILT_IN if m in methods] + [m for m in methods if m not in BUILT_IN]


def _cell(stat: dict | None, fmt: str) -> str:
    if stat is None or stat["mean"] is None:
        return "—"
    text = format(stat["mean"], fmt)
    return f"{text} ± {format(stat['std'], fmt)}" if stat["seeds"] >= 2 and stat["std"] is not None else text


def _table(metrics: dict, columns: list[tuple]) -> tuple[str, list[list[str]]]:
    """(Markdown, CSV rows) of columns [(label, csv name, {method: stat}, format, higher is better)], the
    best model's mean in bold (the expert's reference row is not ranked)."""
    methods = _ordered(metrics["methods"])
    md = ["| Method | " + " | ".join(label for label, *_ in columns) + " |",
          "|" + "---|" * (len(columns) + 1)]
    rows = [["method", *(f"{name}_{part}" for _, name, *_ in columns for part in ("mean", "std"))]]
    texts = {m: [] for m in methods}
    for _, _, stats, fmt, higher in columns:
        values = [s["mean"] for m in methods
                  if m != EXPERT_DRIVER and (s := stats.get(m)) and s["mean"] is not None]
        best = None if higher is None or not values else (max if higher else min)(values)
        for m in methods:
            text, stat = _cell(stats.get(m), fmt), stats.get(m)
            bold = m != EXPERT_DRIVER and best is not None and stat is not None and stat["mean"] == best
            texts[m].append(f"**{text}**" if bold else text)
    for m in methods:
        md.append(f"| {_label(m)} | " + " | ".join(texts[m]) + " |")
        stats = [c[2].get(m) or {"mean": None, "std": None} for c in columns]
        rows.append([m, *("" if v is None else f"{v}" for s in stats for v in (s["mean"], s["std"]))])
    return "\n".join(md) + "\n", rows


def table4(metrics: dict) -> tuple[str, list[list[str]]]:
    """Table IV: every method's closed-loop scores over every driven scenario."""
    cells = metrics["methods"]
    return _table(metrics, [(label, key, {m: c["all"][key] for m, c in cells.items()}, fmt, higher)
                            for key, label, fmt, higher in TABLE4])


def table4_family(metrics: dict) -> tuple[str, list[list[str]]]:
    """Table IV per scenario family: Truck-PDMS, collision rate and the two intrusions."""
    cells = metrics["methods"]
    families = sorted({f for c in cells.values() for f in c["per_family"]})
    spec = {key: (label, fmt, higher) for key, label, fmt, higher in TABLE4}
    return _table(metrics, [
        (f"{f}: {spec[key][0]}", f"{f}_{key}", {m: c["per_family"][f][key] for m, c in cells.items()
                                                 if f in c["per_family"]}, *spec[key][1:])
        for f in families for key in FAMILY_COLUMNS
    ])


# ------------------------------------------------------------------------------------------ agreement


def _means(rows: list[dict], key: str, seeds: set, scenarios: set) -> dict[tuple[str, str], float]:
    """{(method, scenario): mean of `key` over the rows of `seeds`}, each seed weighted alike."""
    by: dict[tuple[str, str, int], list[float]] = {}
    for r in rows:
        if r["seed"] in seeds and r["scenario_id"] in scenarios and math.isfinite(r[key]):
            by.setdefault((r["method"], r["scenario_id"], r["seed"]), []).append(r[key])
    per_seed: dict[tuple[str, str], list[float]] = {}
    for (method, scenario, _), values in by.items():
        per_seed.setdefault((method, scenario), []).append(sum(values) / len(values))
    return {k: sum(v) / len(v) for k, v in per_seed.items()}


def agreement(metrics: dict, closed: list[dict], score_windows: list[dict],
              eval_scenarios: list[dict]) -> dict:
    """Spearman's rho of each pair of ADE, non-reactive and closed-loop Truck-PDMS over the catalog's
    methods (the expert has no open-loop numbers) on the closed loop's scenarios and seeds: over the
    methods' means (interval: resampled methods) and over (method, scenario) (interval: resampled
    scenarios)."""
    seeds, scenarios = set(metrics["protocol"]["seeds"]), set(metrics["protocol"]["scenarios"])
    values = {"ade": _means(eval_scenarios, ADE, seeds, scenarios),
              "open_loop_pdms": _means(score_windows, "pdms", seeds, scenarios),
              "closed_loop_pdms": _means(closed, "pdms", seeds, scenarios)}
    common = set.intersection(*(set(v) for v in values.values())) - {(EXPERT_DRIVER, s) for s in scenarios}
    keys = sorted(common, key=lambda k: ([m.name for m in CATALOG].index(k[0]), k[1]))
    methods = list(dict.fromkeys(m for m, _ in keys))
    method_means = {name: {m: float(np.mean([v[k] for k in keys if k[0] == m])) for m in methods}
                    for name, v in values.items()}
    out = {
        "what": "Spearman rank correlation of each pair of open-loop ADE@6.4s (data/eval), non-reactive "
                "Truck-PDMS (data/score, averaged per (method, seed, scenario)) and closed-loop Truck-PDMS "
                "(data/closed_loop) on the closed loop's scenarios and seeds, the catalog's methods only. "
                "Lower ADE is better and higher Truck-PDMS is: ADE agrees with either PDMS when rho < 0, "
                "the two PDMS agree when rho > 0",
        "seeds": sorted(seeds), "scenarios": sorted(scenarios), "methods": methods,
        "method_means": method_means,
        "pairs": {},
    }
    for name, x, y, sign in PAIRS:
        out["pairs"][name] = {
            "x": x, "y": y, "agreement_sign": sign,
            "methods": rank_correlation([method_means[x][m] for m in methods],
                                        [method_means[y][m] for m in methods], methods),
            "method_scenario": rank_correlation([values[x][k] for k in keys], [values[y][k] for k in keys],
                                                [s for _, s in keys]),
        }
    return out


def _rho(c: dict, clusters: str = "") -> str:
    if c["rho"] is None:
        return "— (too few or constant values)"
    of = f", {c['scenarios']} {clusters}" if clusters else ""
    return f"{c['rho']:+.3f} [{c['ci95'][0]:+.3f}, {c['ci95'][1]:+.3f}] (n = {c['n']}{of})"


def verdict(c: dict, sign: int) -> str:
    if c["rho"] is None:
        return "undefined"
    if c["rho"] * sign <= 0:
        return "no (opposite sign)" if c["rho"] != 0 else "no (rho = 0)"
    low, high = c["ci95"]
    return "yes, interval excludes 0" if low * high > 0 else "same sign, interval includes 0"


def agreement_markdown(result: dict) -> str:
    md = ["| pair | agreement is | over the methods' means (interval: resampled methods) | agrees "
          "| over (method, scenario) (interval: resampled scenarios) | agrees |", "|---|---|---|---|---|---|"]
    for pair in result["pairs"].values():
        sign = pair["agreement_sign"]
        methods, pairs = pair["methods"], pair["method_scenario"]
        md.append(f"| {MEASURES[pair['x']]} vs {MEASURES[pair['y']]} | rho {'<' if sign < 0 else '>'} 0 "
                  f"| {_rho(methods)} | {verdict(methods, sign)} "
                  f"| {_rho(pairs, 'scenarios')} | {verdict(pairs, sign)} |")
    return "\n".join(md) + "\n"


# ------------------------------------------------------------------------- paired differences, failures


def compared_pairs(methods) -> list[tuple[str, str]]:
    """The closed-loop comparisons the report states: every model against CTRV, each FVS against
    Targeted SFT, Targeted against General SFT (those of `methods` that were driven)."""
    pairs = [(m.name, CTRV.name) for m in CATALOG if m.name != CTRV.name]
    pairs += [(FVS_MLP.name, SFT_TARGETED.name), (FVS_TRANSFORMER.name, SFT_TARGETED.name),
              (SFT_TARGETED.name, SFT_GENERAL.name)]
    return [(a, b) for a, b in pairs if a in methods and b in methods]


def comparisons(closed: list[dict], key: str = "pdms") -> list[dict]:
    """Each stated comparison's mean difference of `key` (a - b) over the (seed, scenario) drives both
    methods made, with its 95 % interval from resampling scenarios (a scenario's seeds stay together:
    truckvla.scoring.summary.paired_difference), and what it says at 95 %."""
    value = {(r["method"], r["seed"], r["scenario_id"]): r[key] for r in closed}
    out = []
    for a, b in compared_pairs({r["method"] for r in closed}):
        drives = sorted((s, sc) for m, s, sc in value if m == a and (b, s, sc) in value)
        if not drives:
            continue
        d = paired_difference([value[(a, *k)] for k in drives], [value[(b, *k)] for k in drives],
                              [sc for _, sc in drives])
        low, high = d["ci95"]
        verdict = (f"{a} higher" if low > 0 else f"{b} higher" if high < 0 else "no difference at 95 %")
        out.append({"a": a, "b": b, "key": key, **d, "seeds": len({s for s, _ in drives}),
                    "verdict": verdict})
    return out


def failure_causes(closed: list[dict]) -> dict[str, dict[str, int]]:
    """{method: {what ended its failed drives: count}}: a drive fails at its first violation (a collision,
    leaving the drivable area, a device strike, ...; "driver failure" for an external driver that could
    not drive); "clean" counts the drives without one."""
    out: dict[str, dict[str, int]] = {}
    for r in closed:
        cause = r["first_violation"] or "clean"
        out.setdefault(r["method"], {}).setdefault(cause, 0)
        out[r["method"]][cause] += 1
    return {m: dict(sorted(out[m].items())) for m in _ordered(out)}


def unavoidable_drives(closed: list[dict]) -> list[dict]:
    """The drives (seed, scenario) at whose take-over no proposal of the reference planner avoids a
    contact or leaving the map (closed_loop.reference): events no driver without foresight escapes."""
    return [{"seed": r["seed"], "scenario_id": r["scenario_id"]} for r in closed
            if r["method"] == REFERENCE_PLANNER and r.get("unavoidable_at_take_over")]


def comparisons_markdown(compared: list[dict]) -> str:
    lines = ["| Comparison (Truck-PDMS, a − b) | difference | 95 % interval | drives | verdict |",
             "|---|---|---|---|---|"]
    for c in compared:
        low, high = c["ci95"]
        lines.append(f"| {_label(c['a'])} − {_label(c['b'])} | {c['difference']:+.3f} | [{low:+.3f}, "
                     f"{high:+.3f}] | {c['windows']} ({c['scenarios']} scenarios × {c['seeds']} seeds) | "
                     f"{c['verdict']} |")
    return "\n".join(lines) + "\n"


def causes_markdown(causes: dict[str, dict[str, int]]) -> str:
    kinds = sorted({k for c in causes.values() for k in c if k != "clean"}) + ["clean"]
    lines = ["| Method | " + " | ".join(kinds) + " |", "|" + "---|" * (len(kinds) + 1)]
    for m, c in causes.items():
        lines.append(f"| {_label(m)} | " + " | ".join(str(c.get(k, 0)) for k in kinds) + " |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------- figure


def worst_drives(closed: list[dict]) -> dict[str, dict]:
    """{method: its worst drive's row}: the lowest Truck-PDMS, then a collision, then the larger
    closed-region + road-edge intrusion, then the first scenario id (and seed)."""
    out = {}
    driven = [r for r in closed if not r.get("failure")]  # a drive a driver failed has no MCAP to draw
    for r in sorted(driven, key=lambda r: (r["pdms"], -r["collision"],
                                           -(r["closed_intrusion_m2"] + r["road_edge_m2"]), r["scenario_id"],
                                           r["seed"])):
        out.setdefault(r["method"], r)
    return {m: out[m] for m in _ordered(out)}


def worst_record(worst: dict[str, dict]) -> dict[str, dict]:
    """closed_loop.json's account of each method's worst drive."""
    return {m: {"drive": str(drive_path(r)), **{k: r[k] for k in WORST_KEYS},
                "first_violation_t": r["first_violation_t"] if r["first_violation"] else None}
            for m, r in worst.items()}


def drive_path(row: dict) -> Path:
    return CLOSED_LOOP / "drives" / row["method"] / f"seed{row['seed']}" / f"{row['scenario_id']}.mcap"


def _draw_drive(ax, row: dict) -> None:
    """One drive from its MCAP in the frame of the ego at the take-over: the tractor and trailer every
    FOOTPRINT_EVERY_S of the driven interval, the other actors at ACTOR_INSTANTS instants (fainter
    earlier), and in crimson the ego and the other actors at the first violation."""
    path = drive_path(row)
    if not path.is_file():
        raise StageError(f"{path} not found: re-run the closed_loop stage (dvc repro closed_loop)")
    loaded = load_log(path)
    log, logged = loaded.log, loaded.scene.logged
    start = float(log.metadata["closed_loop_start_s"])

    def ego_at(times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        poses = interpolate_poses(log.pose_t, log.pose, times)
        return poses, footprint_boxes(poses, np.interp(times, logged.ego_t, logged.trailer_yaw), "truck")

    poses, footprints = ego_at(np.arange(start, log.pose_t[-1] + 1e-6, FOOTPRINT_EVERY_S))
    local = frame(poses[0])
    draw_scene(ax, loaded.scene, local)
    agents, valid = logged.actor_boxes(np.linspace(start, log.pose_t[-1], ACTOR_INSTANTS))
    for k in range(ACTOR_INSTANTS):
        draw_boxes(ax, agents[k][valid[k]], local, fc="none", ec="tab:purple", lw=0.8,
                   alpha=0.3 + 0.7 * k / max(ACTOR_INSTANTS - 1, 1))
    _, colour = _style(row["method"])
    draw_boxes(ax, footprints, local, fc="none", ec=colour, lw=0.8)
    driven = local(log.pose[log.pose_t >= start - 1e-6, :2])
    ax.plot(*driven.T, color=colour, lw=1.0)
    violation = ", no violation"
    if row["first_violation"]:
        at = np.array([start + row["first_violation_t"]])
        agents, valid = logged.actor_boxes(at)
        draw_boxes(ax, agents[0][valid[0]], local, fc="none", ec="crimson", lw=1.2)
        draw_boxes(ax, ego_at(at)[1], local, fc="none", ec="crimson", lw=1.2)
        violation = f", {row['first_violation']} {row['first_violation_t']:.1f} s after the take-over"
    side = max(16.0, float(np.abs(driven[:, 1]).max()) + 6.0)
    ax.set_xlim(-25.0, float(driven[:, 0].max()) + 25.0)
    ax.set_ylim(-side, side)
    ax.set_aspect("equal")
    ax.set_title(f"{_label(row['method'])}: {row['scenario_id']} seed {row['seed']}, "
                 f"Truck-PDMS {row['pdms']:.2f}{violation}", fontsize=7)
    ax.tick_params(labelsize=6)


def closed_loop_figure(worst: dict[str, dict], path: Path) -> None:
    """A panel per method: its worst drive (worst_drives)."""
    cols = 2
    rows = math.ceil(len(worst) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(14, 1.9 * rows + 0.6), dpi=110, squeeze=False)
    for ax, row in zip(axes.ravel(), worst.values(), strict=False):
        _draw_drive(ax, row)
    for ax in axes.ravel()[len(worst):]:
        ax.set_axis_off()
    fig.suptitle(f"Each method's worst closed-loop drive: tractor and trailer every {FOOTPRINT_EVERY_S:g} s "
                 "from the take-over; grey travelled way, red closed regions, orange devices, purple other "
                 f"actors at {ACTOR_INSTANTS} instants (fainter earlier); crimson: the ego and the other "
                 "actors at the first violation", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ----------------------------------------------------------------------------------------- markdown


def closed_loop_markdown(metrics: dict, table: str, family_table: str, result: dict,
                         compared: list[dict] | None = None, causes: dict | None = None,
                         unavoidable: list[dict] | None = None) -> str:
    proto = metrics["protocol"]
    not_driven = metrics["not_driven"]
    skipped = ("Not driven: " + "; ".join(f"{n['file']}: {n['reason']}" for n in not_driven) + ".\n"
               if not_driven else "")
    failures = metrics.get("failures") or []
    if failures:  # external drivers (closed_loop.drivers) that could not drive: Truck-PDMS 0, no events
        skipped += ("Failed by their driver (scored Truck-PDMS 0, the other columns not measured): "
                    + "; ".join(f"{f['method']} on {f['scenario_id']} (seed {f['seed']}): {f['failure']}: "
                                f"{f['reason']}" for f in failures) + ".\n")
    scenarios, n = proto["scenarios"], len(result["scenarios"])
    distinct = math.comb(2 * n - 1, n)  # different multisets of n scenarios drawn with replacement
    coarse = (f"Resampling {n} scenarios gives only {distinct} different resamples, so the (method, "
              "scenario) intervals are coarse." if distinct < BOOTSTRAP else "")
    return f"""## Closed loop (Table IV): every method drives, the traffic reacting

Each method drives {len(scenarios)} test scenarios ({", ".join(scenarios)}) in the world from the logged
history on, replanning at {proto["replan_hz"]:g} Hz, with the noise seeds {proto["seeds"]}; the other
traffic reacts to it. The world's expert driver drives them the same way (the reference row).
{proto["definition"]}. Mean over scenarios, ± sample std over seeds where there are at least two.
Collision rate: the share of drives in which the tractor or trailer touches a vehicle or pedestrian;
the intrusions: the swept envelope's area inside a closed work-zone/incident region and beyond the
travelled way's edges; device strikes per drive and each drive's smallest clearance to a device;
progress along the road over the expert's on the same interval; comfort violations: steps beyond a
comfort or stability limit. Bold marks the best model per column (progress is not ranked). {skipped}

{table}
{paired_section(compared, causes, len(proto["seeds"]), unavoidable)}
### Per family

{family_table}
### Do open-loop ADE, non-reactive and closed-loop Truck-PDMS rank the methods alike?

Spearman's rank correlation over the {len(result["methods"])} models (the expert has no open-loop numbers)
on the closed loop's {n} scenarios and seeds {result["seeds"]}. Lower ADE is better and higher
Truck-PDMS is, so ADE agrees with a Truck-PDMS when rho is negative, and the two Truck-PDMS agree when
it is positive. {coarse}

{agreement_markdown(result)}
![closed loop](closed_loop.png)
"""


def paired_section(compared: list[dict] | None, causes: dict | None, n_seeds: int,
                   unavoidable: list[dict] | None = None) -> str:
    if not compared and not causes:
        return ""
    out = ""
    if compared:
        out += f"""### Paired differences

Every comparison the report states, as the mean difference of closed-loop Truck-PDMS over the drives
both methods made (same scenario, same noise seed), with a 95 % interval from resampling scenarios
(a scenario's seeds together). {n_seeds} noise seed(s): one seed's interval holds that seed's noise
fixed, so it does not cover the noise (the seed count is `closed_loop.seeds`).

{comparisons_markdown(compared)}
"""
    if causes:
        out += f"""### What ended the failed drives

Drives per method by their first violation (the events of `truckvla/scoring/planning_score.py`;
"driver failure": an external driver could not drive), and the clean ones.

{causes_markdown(causes)}
"""
    if unavoidable is not None:
        listed = "; ".join(f"{u['scenario_id']} (seed {u['seed']})" for u in unavoidable) or "none"
        out += f"""Already unavoidable at the take-over (no proposal of the PDM-Closed-style planner avoids a
contact or leaving the map): {listed}.

"""
    return out
