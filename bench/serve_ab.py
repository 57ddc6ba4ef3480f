"""Two ``gats-serve`` builds side by side (a change's A/B as a client sees it): 8- and
32-env vector dream frames/s and plan latency at depth 2 and 3, one release server at a
time (started and stopped here), rounds alternating which build goes first; medians.

    cp target/release/gats-serve /tmp/gats-serve-before    # then change and rebuild
    .venv/bin/python bench/serve_ab.py /tmp/gats-serve-before target/release/gats-serve [--rounds 6]

Prints ``ROW <name> <a> <b> <b speed / a speed>``.
"""

from __future__ import annotations

import argparse

from servers import print_ab, served_speed


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a")
    p.add_argument("b")
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--steps", type=int, default=10)
    args = p.parse_args()
    results: dict[str, list[dict[str, float]]] = {"a": [], "b": []}
    for r in range(args.rounds):
        for side in ("a", "b") if r % 2 == 0 else ("b", "a"):
            m = served_speed(getattr(args, side), [], r, args.steps)
            results[side].append(m)
            print(f"# round {r} {side}: " + ", ".join(f"{k} {v:.1f}" for k, v in m.items()))
    print_ab(results)


if __name__ == "__main__":
    main()
