"""How long a reliable send to a robot that is not there takes to give up.

    python benchmarks/bench_giveup.py [--seeds 40] [--text "<GOTO> bay 3"]

Issue "Reliable delivery": ``artoo-tx --to 3 --reliable`` (no robot 3) must
exit non-zero within 30 s. This runs the link's own rules
(``edge_runtime.link.LinkCore``) on a quiet simulated air (bench_link's
simulator) with one sender and one other robot that never answers for robot 3,
once per seed (each seed draws other backoffs), and prints the time from
submit to give-up. A live ``artoo-tx`` adds its start-up (model load, audio
device open: about 1 s on the 2-core development machine) on top.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if not __package__ and str(REPO) not in sys.path:  # run as a script (python benchmarks/x.py)
    sys.path.insert(0, str(REPO))

from benchmarks import bench_link as bl  # noqa: E402
from benchmarks.streams import load_bundle  # noqa: E402
from edge_runtime import vocab  # noqa: E402
from edge_runtime.link import LinkTiming  # noqa: E402

TARGET_S = 30.0


def give_up_s(bundle, text: str, seed: int) -> tuple[float, int]:
    """(seconds from submit to give-up, tries) of one send to an absent robot."""
    t = LinkTiming()
    plan = [(3, vocab.encode(text))]
    robots = [bl.make_robot(i, bundle, plan if i == 1 else [], True, seed, t) for i in (1, 2)]
    bl.simulate(robots, bl.Air(60.0, 0.0, seed), 55.0, progress=False)
    out = robots[0].sent[0]
    if out.state != "failed" or out.latency_s is None:
        raise RuntimeError(f"seed {seed}: the send ended {out.state!r}, not given up")
    return float(out.latency_s), int(out.tries)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_giveup", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=40, help="sends, one per seed (default 40)")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--text", default="<GOTO> bay 3")
    ap.add_argument("--models", default=None)
    a = ap.parse_args(argv)
    if a.seeds < 1:
        ap.error("--seeds must be at least 1")
    bundle = load_bundle(a.models)
    times, tries = [], set()
    for k, seed in enumerate(range(a.first_seed, a.first_seed + a.seeds)):
        s, n = give_up_s(bundle, a.text, seed)
        times.append(s)
        tries.add(n)
        print(f"\r[giveup] {k + 1}/{a.seeds}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    x = np.array(times)
    print(f"give-up of a reliable send to an absent robot ({a.text!r}), {a.seeds} seeds, tries {sorted(tries)}:")
    print(f"  median {np.median(x):.2f} s, p95 {np.percentile(x, 95):.2f} s, max {x.max():.2f} s, "
          f"min {x.min():.2f} s (simulated, without a CLI's start-up)")
    print(f"  over {TARGET_S - 1:.0f} s (within ~1 s of the {TARGET_S:.0f} s target once a CLI starts): "
          f"{int((x > TARGET_S - 1).sum())} of {a.seeds}; over {TARGET_S:.0f} s: {int((x > TARGET_S).sum())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
