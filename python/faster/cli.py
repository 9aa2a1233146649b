"""The `faster` command. Subcommands: ``demo``, ``schedule`` (later issues add train, collect,
rollout, eval, serve and study)."""

from __future__ import annotations

import argparse
import sys


def _demo(args: argparse.Namespace) -> int:
    from . import demo

    return demo.main(horizon=args.horizon, steps=args.steps, alpha=args.alpha, delay=args.delay,
                     execution_horizon=args.execution_horizon, action_dim=args.action_dim, seed=args.seed)


def _schedule(args: argparse.Namespace) -> int:
    from . import ConstantSchedule, HorizonAwareSchedule
    from .demo import grid

    sched = (ConstantSchedule(args.horizon, args.steps) if args.constant
             else HorizonAwareSchedule(args.horizon, args.steps, alpha=args.alpha, u0=args.u0))
    print(repr(sched))
    print(grid(sched, args.delay))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="faster", description="FASTER: real-time flow VLA sampling.")
    sub = parser.add_subparsers(dest="command", required=True)

    def common(p: argparse.ArgumentParser, horizon: int) -> None:
        p.add_argument("--horizon", type=int, default=horizon, help="prediction horizon H")
        p.add_argument("--steps", type=int, default=10, help="Euler steps N")
        p.add_argument("--alpha", type=float, default=0.6, help="HAS shape exponent")
        p.add_argument("--delay", type=int, default=2, help="prefix length d")

    p = sub.add_parser("demo", help="show a HAS schedule and a streamed sample")
    common(p, 16)
    p.add_argument("--execution-horizon", type=int, default=5, help="execution horizon s (early stop)")
    p.add_argument("--action-dim", type=int, default=7)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_demo)

    p = sub.add_parser("schedule", help="print which action is final after which step")
    common(p, 16)
    p.add_argument("--u0", type=float, default=None)
    p.add_argument("--constant", action="store_true", help="the constant schedule instead of HAS")
    p.set_defaults(func=_schedule)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from .errors import FasterError

    try:
        return args.func(args)
    except FasterError as exc:
        print(f"faster: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
