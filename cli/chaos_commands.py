"""`edgepose bench chaos`: the fuzz suite of tests/test_fault_fuzz.py at scale, with the counts it kept."""
import json

from .core_commands import bench_subparsers, seed
from .errors import CliError


def register(subparsers) -> None:
    chaos = bench_subparsers(subparsers).add_parser(
        "chaos", help="fuzz the real backend, a sensor's feedback socket and the fleet; print the counts",
        description="Rounds of random and mutated Frame2D, Feedback2D and fleet messages (sensor and operator "
                    "sockets) into the real parts on loopback, until the time is up. Exits 1 if a part "
                    "crashed, hung or left a message uncounted.")
    chaos.add_argument("--minutes", type=float, default=1.0, help="how long to run (default 1)")
    chaos.add_argument("--per-round", type=int, default=2000, help="messages per socket and round (default 2000)")
    chaos.add_argument("--seed", type=seed, default=0, help="seed of the first round (default 0)")
    chaos.set_defaults(func=bench_chaos)


def bench_chaos(args) -> int:
    if not args.minutes > 0 or args.per_round < 1:
        raise CliError("--minutes must be > 0 and --per-round >= 1, got %r and %r" % (args.minutes, args.per_round))
    from edgepose.sim import chaos

    try:
        totals = chaos.chaos(args.minutes, args.per_round, args.seed)
    except AssertionError as exc:  # a part hung or stopped answering
        print(json.dumps({"failed": str(exc)}))
        return 1
    print(json.dumps(totals, indent=1, sort_keys=True))
    rounds = totals["rounds"]["count"]
    backend, feedback, fleet = totals["backend"], totals["feedback"], totals["fleet"]
    healthy = (backend["alive"] == fleet["alive"] == rounds and backend["received"] == backend["sent"]
               and feedback["counted"] == feedback["sent"] and fleet["handled"] + fleet["dropped"] == fleet["sent"]
               and fleet["admin_answered"] == fleet["admin_sent"])
    return 0 if healthy else 1
