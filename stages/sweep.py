"""DVC stage `sweep` (a matrix): one data-efficiency member per (source, budget, draw).

  python -m stages.sweep SOURCE BUDGET DRAW

trains SFT from Base on draw DRAW of the BUDGET-scenario subset of SOURCE's train split (the split
manifest's budgets), with the profile's common update budget `sft.train` unchanged and selection on
SOURCE's val split, then scores the selected weights on the test corpus with the eval protocol's
windows and seeds at K_cand = 1. Writes data/sweep/SOURCE-BUDGET-DRAW/ (model + metrics.json with the
training summary and "test": {metric: {"mean", "std"}}). One MLflow run per member, nested under the
sweep's parent run (explicit parent id, created once by whichever member comes first).

dvc.yaml builds the matrix from the base split.sources and split.budgets; a profile may sweep a subset
of those budgets, and a member outside the active profile only records that it was skipped. Members
are independent: `make study` and the Prefect study flow run them side by side, one torch thread each.
"""

from __future__ import annotations

import argparse

from stages.lib.common import params, run, write_json
from stages.lib.sweep import OUT, member_name, skip_reason


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("source")
    ap.add_argument("budget", type=int)
    ap.add_argument("draw", type=int)
    args = ap.parse_args()
    p = params()
    out_dir = OUT / member_name(args.source, args.budget, args.draw)
    reason = skip_reason(p, args.source, args.budget, args.draw)
    if reason:
        write_json(
            out_dir / "metrics.json",
            {"source": args.source, "budget": args.budget, "draw": args.draw, "skipped": reason},
        )
        print(f"sweep {out_dir.name}: skipped ({reason})")
        return
    # Imported only for members that train: a skipped member finishes in well under a second. The member
    # module imports no stage module (nor this one): no import circle.
    from stages.lib.sweep_member import train_member

    train_member(p, args.source, args.budget, args.draw, out_dir)


if __name__ == "__main__":
    run(main)

