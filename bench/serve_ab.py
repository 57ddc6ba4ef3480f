"""Two ``gats-serve`` builds side by side (a change's A/B as a client sees it): 8- and
32-env vector dream frames/s, the 16-env real vector env's steps/s and plan latency at
depth 2 and 3, one release server at a time (started and stopped here), rounds
alternating which build goes first; medians.

    cp target/release/gats-serve /tmp/gats-serve-before    # then change and rebuild
    .venv/bin/python bench/serve_ab.py /tmp/gats-serve-before target/release/gats-serve \
        [--rounds 6] [--parts dream,real,plan]

Prints ``ROW <name> <a> <b> <b speed / a speed>``.
"""

from __future__ import annotations

import argparse

from servers import PARTS, alternate, print_ab


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a")
    p.add_argument("b")
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--parts", default=",".join(PARTS), help="which of dream, real, plan to measure")
    args = p.parse_args()
    parts = tuple(args.parts.split(","))
    if unknown := set(parts) - set(PARTS):
        p.error(f"unknown parts {sorted(unknown)}: choose from {', '.join(PARTS)}")
    results = alternate({"a": (args.a, []), "b": (args.b, [])}, args.rounds, args.steps, parts)
    print_ab(results)


if __name__ == "__main__":
    main()
