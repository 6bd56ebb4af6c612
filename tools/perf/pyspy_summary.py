"""Self and inclusive sample shares of a py-spy ``--format raw`` profile (collapsed stacks).

With ``--threads`` profiles (stacks start with ``thread (tid): name``) it prints each thread's
sample count and the shares of the event loop's thread (MainThread) only."""

from __future__ import annotations

import collections
import sys


def main(path: str, top: int = 25) -> None:
    self_n: collections.Counter[str] = collections.Counter()
    incl: collections.Counter[str] = collections.Counter()
    total = 0
    threads: collections.Counter[str] = collections.Counter()
    with open(path) as f:
        lines = [ln.rstrip().rpartition(" ") for ln in f]
    for stack, _, n in lines:
        if stack.startswith("thread ("):
            threads[stack.split(";")[0]] += int(n)
    if threads:
        print("samples per thread:", dict(threads.most_common()))
    for stack, _, n in lines:
        if not stack:
            continue
        frames = stack.split(";")
        if threads:
            if "MainThread" not in frames[0]:
                continue
            frames = frames[1:]
        count = int(n)
        total += count
        self_n[frames[-1]] += count
        for fr in set(frames):
            incl[fr] += count
    print(f"samples {total}" + (" (MainThread)" if threads else ""))
    print("--- self %")
    for fr, n in self_n.most_common(top):
        print(f"{100 * n / total:5.1f} {fr}")
    print("--- inclusive % (edge code)")
    for fr, n in incl.most_common():
        if "edge_service/" in fr or "ugvedge/" in fr:
            print(f"{100 * n / total:5.1f} {fr}")


if __name__ == "__main__":
    main(sys.argv[1])
