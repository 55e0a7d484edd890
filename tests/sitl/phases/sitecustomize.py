"""Where a ``sitl-sim`` process's CPU goes, by phase of its clock loop (a measuring tool).

    SITL_SIM_PHASES=/tmp/phases.txt PYTHONPATH=tests/sitl/phases \\
        mission-planner demo missions/scenario1.toml --followers 3 --no-plots

Python imports this file at start-up in every process of the run; only a ``sitl_sim.cli``
process with SITL_SIM_PHASES set wraps a few methods with thread-CPU clocks and writes, at exit,
seconds / calls / microseconds per call of each (nested: ``vehicle.tick`` includes
``send_due``, ``gate_holds`` includes ``on_readable`` and ``select``). Costs ~1 us per wrapped
call, so the totals are ~5 % above an unwrapped run's.
"""
import os
import sys

if "sitl_sim.cli" in sys.argv and os.environ.get("SITL_SIM_PHASES"):
    import atexit
    import collections
    import time

    from sitl_sim import endpoint as _E
    from sitl_sim import simulator as _S
    from sitl_sim import vehicle as _V

    _acc: collections.Counter = collections.Counter()
    _cnt: collections.Counter = collections.Counter()
    _clock = time.thread_time_ns

    def _wrap(cls, name: str, label: str) -> None:
        f = getattr(cls, name, None)
        if f is None:          # another tree's simulator without this method
            return

        def timed(*a, **k):
            t0 = _clock()
            try:
                return f(*a, **k)
            finally:
                _acc[label] += _clock() - t0
                _cnt[label] += 1
        setattr(cls, name, timed)

    _wrap(_S.Simulator, "_loop", "clock loop (all)")
    _wrap(_S.Simulator, "_tick", "sim._tick (a step; at a boundary its output)")
    _wrap(_S.Simulator, "_steps_between", "sim._steps_between (the steps before a boundary)")
    _wrap(_V.Vehicle, "tick", "vehicle.tick (physics + send_due)")
    _wrap(_V.Vehicle, "_send_due", "send_due (build + frame telemetry)")
    _wrap(_E.Endpoint, "release", "release (boundary sendto)")
    _wrap(_S.Simulator, "_gate_holds", "gate_holds (waiting, incl. on_readable)")
    _wrap(_V.Vehicle, "on_readable", "on_readable (receive + handle)")
    _wrap(_S.Simulator, "_service", "service (poll + on_readable)")

    def _dump() -> None:
        with open(os.environ["SITL_SIM_PHASES"], "w") as fh:
            for k in sorted(_acc, key=_acc.get, reverse=True):
                fh.write(f"{_acc[k] / 1e9:8.3f} s {_cnt[k]:8d} calls {_acc[k] / max(_cnt[k], 1) / 1e3:8.1f} us/call"
                         f"  {k}\n")
    atexit.register(_dump)
