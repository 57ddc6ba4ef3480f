"""The served model in f32 against bf16 (``gats-serve --precision``), side by side:

8- and 32-env vector dream frames/s and plan latency at depth 2 and 3 from a client, one release
server at a time (started and stopped here), rounds alternating which precision goes
first; medians. bf16 needs a CPU with AMX tiles (the server refuses to start without).

    .venv/bin/python bench/precision.py [--server target/release/gats-serve] [--rounds 4]

Prints ``ROW <name> <f32> <bf16> <bf16 speed / f32 speed>``.
"""

from __future__ import annotations

import argparse

from servers import print_ab, served_speed


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--server", default="target/release/gats-serve")
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--steps", type=int, default=8)
    args = p.parse_args()
    results: dict[str, list[dict[str, float]]] = {"f32": [], "bf16": []}
    for r in range(args.rounds):
        for precision in ("f32", "bf16") if r % 2 == 0 else ("bf16", "f32"):
            m = served_speed(args.server, ["--precision", precision], r, args.steps)
            results[precision].append(m)
            print(f"# round {r} {precision}: " + ", ".join(f"{k} {v:.1f}" for k, v in m.items()))
    print_ab(results)


if __name__ == "__main__":
    main()
