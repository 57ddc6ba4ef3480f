"""The served model in f32 against a reduced precision (``gats-serve --precision``), side by
side: 8- and 32-env vector dream frames/s and plan latency at depth 2 and 3 from a client, one
release server at a time (started and stopped here), rounds alternating which precision goes
first; medians. bf16 needs a CPU with AMX tiles, int8 one with AVX-512 VNNI (the server
refuses to start without).

    .venv/bin/python bench/precision.py [--against int8|bf16] [--server target/release/gats-serve]
        [--rounds 4]

Prints ``ROW <name> <f32> <other> <other speed / f32 speed>``.
"""

from __future__ import annotations

import argparse

from servers import alternate, print_ab


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--server", default="target/release/gats-serve")
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--against", choices=("int8", "bf16"), default="int8")
    args = p.parse_args()
    sides = {precision: (args.server, ["--precision", precision]) for precision in ("f32", args.against)}
    # The nets' precision does not touch the real env.
    results = alternate(sides, args.rounds, args.steps, ("dream", "plan"))
    print_ab(results)


if __name__ == "__main__":
    main()
