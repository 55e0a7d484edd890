"""The default mission client's upload + verify through the lossy relay on a real autopilot, as a
measurement: N trials of an M-item planned mission (30 % loss each way, 5 % duplicates and
reordering), on the instances kept for reliability measurements (ArduPlane 40-49, PX4 8), so it
can run beside the test suite's peer tests.

    python tests/peer/measure/lossy_upload.py --kind arduplane --trials 20 --items 100
    python tests/peer/measure/lossy_upload.py --kind px4 --trials 20 --items 100

The trial, the relay and the verdict are those of ``tests/peer/test_peer_reliability.py``
(``run``): a success is an upload every item of which was acknowledged, two lossy downloads and a
clean one identical, and the clean one what the autopilot family stores of the items sent.
Exit 0 when at least ``trials - 1`` succeeded, 1 otherwise, 2 when the autopilot is absent.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE.parents[1]))
import peers  # noqa: E402
import test_peer_reliability as rel  # noqa: E402

INSTANCES = {"arduplane": (40, 49), "px4": (8, 8)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kind", choices=("arduplane", "px4"), required=True)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--items", type=int, default=100)
    ap.add_argument("--speedup", type=float, default=None,
                    help="autopilot speed-up (default: 5 for ArduPlane, 1 for PX4)")
    ap.add_argument("--seed0", type=int, default=0)
    ap.add_argument("--json", metavar="FILE", help="also write the per-trial figures as JSON")
    a = ap.parse_args(argv)
    if a.trials < 1 or a.items < 10:
        ap.error("--trials must be >= 1 and --items >= 10")
    if peers.find(a.kind) is None:
        print(peers.missing_reason(a.kind), file=sys.stderr)
        return 2
    lo, hi = INSTANCES[a.kind]
    if a.kind == "arduplane":
        def start(**k):
            return peers.start_arduplane(home=rel.HOME, instance=peers._pick_instance("arduplane", lo, hi), **k)
    else:
        def start(**k):
            return peers.start_px4(home=rel.HOME[:3], instance=peers._pick_instance("px4", lo, hi), **k)
    s = rel.run(a.kind, start, a.trials, a.items, a.speedup, a.seed0)
    print(s.table(), flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps({"kind": a.kind, "trials": a.trials, "items": a.items,
                                            "successes": s.successes, "table": s.table()}, indent=1))
    return 0 if s.successes >= a.trials - 1 else 1


if __name__ == "__main__":
    raise SystemExit(main())
