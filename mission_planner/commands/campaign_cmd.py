"""`mission-planner campaign CAMPAIGN.toml --out DIR`: a grid of plan / formation / demo runs on a
local process pool or a Dask cluster, appended to DIR/runs.parquet, resumable, summarised."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..errors import InputError

__all__ = ["register"]


def _run(args: argparse.Namespace) -> int:
    from ..campaign import (dask_executor, format_summary, load_campaign, local_executor, run_campaign,
                            write_summary)

    if args.workers is not None and args.workers < 1:
        raise InputError(f"must be >= 1, got {args.workers}", field="--workers")
    if args.workers is not None and args.scheduler:
        raise InputError("the cluster's workers run the tasks; --workers is for the local pool",
                         field="--workers")
    camp = load_campaign(args.campaign)              # bad input fails before anything is written
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a folder", file=str(out), field="--out")
    if args.summary_only:
        from ..campaign import ResultStore

        by_id = {r["run_id"]: r for r in ResultStore(out).read()}
        rows = [by_id[s.run_id] for s in camp.runs if s.run_id in by_id]
        if not rows:
            raise InputError("no run of this campaign in the table yet", file=str(out), field="--out")
        summary = write_summary(rows, out, camp.name)
        print(f"{len(rows)} of {len(camp.runs)} runs in the table")
        print(format_summary(summary))
        return 0
    client = None
    if args.scheduler:
        executor, client = dask_executor(args.scheduler)
        where = f"Dask scheduler {args.scheduler}"
    else:
        executor = local_executor(args.workers)
        where = f"{executor._max_workers} local worker(s)"
    out.mkdir(parents=True, exist_ok=True)
    print(f"campaign {camp.name}: {len(camp.runs)} runs on {where} -> {out / 'runs.parquet'}", file=sys.stderr)
    try:
        res = run_campaign(camp, out, executor, progress=sys.stderr)
    finally:
        executor.shutdown(wait=True)
        if client is not None:
            client.close()
    summary = write_summary(res.rows, out, camp.name, res.wall_s)
    print(f"{res.executed} run(s) executed, {res.skipped} already in the table, {res.wall_s:.1f} s")
    print(format_summary(summary))
    print(f"wrote {out / 'runs.parquet'}, {out / 'summary.json'}, {out / 'length_gap.png'}, "
          f"{out / 'min_threat_distance.png'}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("campaign", help="run a grid of plan/formation/demo runs (process pool or Dask), "
                                        "resumable, into DIR/runs.parquet")
    p.add_argument("campaign", metavar="CAMPAIGN.toml", help="the grid (see docs/campaigns.md)")
    p.add_argument("--out", required=True, metavar="DIR", help="results folder (runs.parquet, summary.json, plots)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="Dask scheduler, e.g. tcp://127.0.0.1:8786 (default: a local process pool)")
    p.add_argument("--workers", type=int, default=None, help="local pool processes (default: all cores)")
    p.add_argument("--summary-only", action="store_true",
                   help="summarise the runs already in DIR (e.g. of a campaign still going on); run nothing")
    p.set_defaults(func=_run)
