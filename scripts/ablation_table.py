#!/usr/bin/env python3
"""Markdown tables of the paper's ablation shape from scripts/evaluate.sh folders.

    scripts/ablation_table.py NAME=EVAL_DIR [NAME=EVAL_DIR ...]

For each model: Table 1/3 (AP50, AR50, AP, AR on the blurred benchmark, all classes and drone),
Table 5 (drone AP50 by blur level), the sharp frames and the Anti-UAV cross-camera check. Reads
<dir>/{svanstrom_blurred,svanstrom_sharp,antiuav_blurred}_eval.json as jfd3_eval --json writes them.
"""
import json
import os
import sys

LEVELS = ("severe", "moderate", "mild")


def fmt(v):
    return "–" if v is None or v < 0 else f"{v:.3f}"


def load(folder, name):
    path = os.path.join(folder, f"{name}_eval.json")
    return json.load(open(path)) if os.path.exists(path) else None


def main(argv):
    runs = [a.split("=", 1) for a in argv]
    if not runs or any(len(r) != 2 for r in runs):
        print(__doc__, file=sys.stderr)
        return 2
    print("Blurred svanstrom val benchmark (2,260 images), all classes (mean over the 4) | drone:\n")
    print("| model | AP50 | AR50 | AP | AR | drone AP50 | drone AR50 | drone AP | drone AR |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, folder in runs:
        e = load(folder, "svanstrom_blurred")
        a, d = e["all"], e["per_class"]["drone"]
        print(f"| {name} | " + " | ".join(fmt(x[k]) for x in (a, d) for k in ("AP50", "AR50", "AP", "AR100")) + " |")
    print("\nBy blur level (drone AP50 / all-class AP50):\n")
    print("| model | " + " | ".join(LEVELS) + " | sharp frames | Anti-UAV 640×512 (blurred, drone) |")
    print("|---|" + "---|" * (len(LEVELS) + 2))
    for name, folder in runs:
        e = load(folder, "svanstrom_blurred")
        cells = []
        for level in LEVELS:
            b = e["by"]["blur_level"].get(level)
            cells.append("–" if b is None else f"{fmt(b['per_class']['drone']['AP50'])} / {fmt(b['all']['AP50'])}")
        s = load(folder, "svanstrom_sharp")
        cells.append("–" if s is None else f"{fmt(s['per_class']['drone']['AP50'])} / {fmt(s['all']['AP50'])}")
        u = load(folder, "antiuav_blurred")
        cells.append("–" if u is None else fmt(u["all"]["AP50"]))
        print(f"| {name} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
