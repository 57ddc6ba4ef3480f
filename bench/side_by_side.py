"""Served and in-process figures of the same work, measured in alternating rounds.

    .venv/bin/python bench/side_by_side.py SERVED_1 INPROC_1 [SERVED_2 INPROC_2 ...]

Each SERVED file is one round of ``bench/dream.py`` (``ROW <name> <value> <goal> <ratio>``
lines), each INPROC file the in-process round that ran right after it (``cargo bench
--bench model_speed``: ``ROW <name> <value>``). The shared machine's speed drifts by up to
2x within minutes, so a served figure is only set against the in-process one of its own
round: the speed ratio printed is the median over rounds of each round's ratio, beside
the medians of the two sides. Prints three blocks of ``ROW`` lines:

- the served figures against their goals (medians over rounds);
- the in-process figures (medians over rounds);
- ``ROW <name> <served> <inproc> <speed_ratio>``: served speed over in-process speed
  (a time's speed is its inverse), per round, then its median.
"""

from __future__ import annotations

import statistics
import sys


def rows(path: str) -> dict[str, list[float]]:
    """Every ``ROW`` line of `path` by name: its numbers."""
    out: dict[str, list[float]] = {}
    with open(path) as f:
        for line in f:
            parts = line.split()
            if parts and parts[0] == "ROW":
                out[parts[1]] = [float(x) for x in parts[2:]]
    return out


def speed_ratio(name: str, served: float, inproc: float) -> float:
    """Served speed over in-process speed: times are inverted, rates taken as they are."""
    return inproc / served if name.endswith("_ms") else served / inproc


def main(paths: list[str]) -> None:
    if not paths or len(paths) % 2:
        sys.exit(__doc__)
    served = [rows(p) for p in paths[0::2]]
    inproc = [rows(p) for p in paths[1::2]]
    print(f"# {len(served)} rounds, served and in-process alternating; medians over rounds")
    print("## served: ROW name value goal value/goal")
    for name in served[0]:
        vals = [r[name] for r in served if name in r]
        value = statistics.median(v[0] for v in vals)
        goal = statistics.median(v[1] for v in vals) if len(vals[0]) > 1 else float("nan")
        print(f"ROW {name} {value:g} {goal:g} {value / goal:.2f}")
    print("## in process: ROW name value")
    for name in inproc[0]:
        print(f"ROW {name} {statistics.median(r[name][0] for r in inproc if name in r):g}")
    print("## served against in-process: ROW name served inproc speed_ratio (goal >= 0.9, vector dream)")
    for name in inproc[0]:
        rounds = zip(served, inproc, strict=True)
        pairs = [(s[name][0], i[name][0]) for s, i in rounds if name in s and name in i]
        if not pairs:
            continue
        ratios = [speed_ratio(name, s, i) for s, i in pairs]
        each = " ".join(f"{r:.2f}" for r in ratios)
        s_med = statistics.median(s for s, _ in pairs)
        i_med = statistics.median(i for _, i in pairs)
        print(f"ROW {name} {s_med:g} {i_med:g} {statistics.median(ratios):.2f}")
        print(f"# {name}: per-round speed ratios {each}")


if __name__ == "__main__":
    main(sys.argv[1:])
