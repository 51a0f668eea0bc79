#!/usr/bin/env python3
"""Sum the JUnit XML results under a folder (gtest, rostest, pytest) into one verdict.

catkin's own `catkin_test_results` does the same for catkin tests, but pytest's file and a missing
result file (a test binary that crashed before writing XML) need handling here too: catkin writes a
'MISSING-...' placeholder failure for those, which is counted as a failure.

Prints a line per file with failures, then "N passed, N failed[, N skipped]".
Exit status: 0 if nothing failed and at least one test ran, else 1.
"""
import sys
import xml.etree.ElementTree as ET
from pathlib import Path


def count_file(path: Path):
    root = ET.parse(path).getroot()
    suites = [root] if root.tag == "testsuite" else root.iter("testsuite")
    passed = failed = skipped = 0
    failures = []
    for suite in suites:
        for case in suite.iter("testcase"):
            name = f"{case.get('classname', '')}.{case.get('name', '')}"
            if case.find("failure") is not None or case.find("error") is not None:
                failed += 1
                failures.append(name)
            elif case.find("skipped") is not None:
                skipped += 1
            else:
                passed += 1
    return passed, failed, skipped, failures


def main() -> int:
    folder = Path(sys.argv[1] if len(sys.argv) > 1 else ".")
    total_p = total_f = total_s = 0
    for path in sorted(folder.rglob("*.xml")):
        try:
            p, f, s, failures = count_file(path)
        except ET.ParseError as err:
            print(f"{path}: unreadable result file ({err})")
            p, f, s, failures = 0, 1, 0, [path.name]
        if path.name.startswith("rostest-"):
            # rostest's own wrapper record repeats the test node's cases (in rosunit-*.xml);
            # it only adds information when the node failed to run at all.
            p = s = 0
        total_p, total_f, total_s = total_p + p, total_f + f, total_s + s
        print(f"  {path.relative_to(folder)}: {p} passed, {f} failed, {s} skipped")
        for name in failures:
            print(f"    FAILED {name}")
    line = f"{total_p} passed, {total_f} failed"
    if total_s:
        line += f", {total_s} skipped"
    print(line)
    return 0 if total_f == 0 and total_p > 0 else 1


if __name__ == "__main__":
    sys.exit(main())
