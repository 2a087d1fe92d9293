"""Score per module from ``mutmut results --all true`` (make mutate): a markdown table."""
import collections
import re
import sys


def main(path):
    counts = collections.defaultdict(collections.Counter)
    with open(path) as fh:
        for line in fh:
            m = re.match(r"\s*densebody_addon\.core\.(\w+)\.\S+: (.+)$", line)
            if m:
                counts[m.group(1)][m.group(2).strip()] += 1
    print("| module | mutants | killed | survived | no test reaches it | timeout | score |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for module, c in sorted(counts.items()):
        total = sum(c.values())
        killed = c["killed"]
        reached = total - c["no tests"]
        score = killed / reached if reached else float("nan")
        print(f"| {module}.py | {total} | {killed} | {c['survived']} | {c['no tests']} | "
              f"{c['timeout']} | {score:.0%} |")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "mutation_results.txt")
