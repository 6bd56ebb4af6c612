"""Self and inclusive sample shares of a py-spy ``--format raw`` profile (collapsed stacks)."""

from __future__ import annotations

import collections
import sys


def main(path: str, top: int = 25) -> None:
    self_n: collections.Counter[str] = collections.Counter()
    incl: collections.Counter[str] = collections.Counter()
    total = 0
    with open(path) as f:
        for line in f:
            stack, _, n = line.rstrip().rpartition(" ")
            if not stack:
                continue
            count = int(n)
            total += count
            frames = stack.split(";")
            self_n[frames[-1]] += count
            for fr in set(frames):
                incl[fr] += count
    print(f"samples {total}")
    print("--- self %")
    for fr, n in self_n.most_common(top):
        print(f"{100 * n / total:5.1f} {fr}")
    print("--- inclusive % (edge code)")
    for fr, n in incl.most_common():
        if "edge_service/" in fr or "ugvedge/" in fr:
            print(f"{100 * n / total:5.1f} {fr}")


if __name__ == "__main__":
    main(sys.argv[1])
