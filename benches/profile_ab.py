#!/usr/bin/env python3
"""What a build profile costs at run time: the same commands under two `mcrl` binaries.

    python3 benches/profile_ab.py OLD_MCRL NEW_MCRL --store STORE --logs LOGS [--rounds 5]

Runs SQL queries over STORE (a large store makes execution, not planning, the cost) and a
one-core `mcrl ingest` of LOGS with each binary, alternating old and new round by round so
that drift on a shared machine falls on both. Prints the median seconds of each and the ratio
new/old (above 1: the new binary is slower), and a JSON line per command for scripts.
"""

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

QUERIES = [
    ("count frames", "SELECT count(*) FROM frames"),
    (
        "aggregate per log",
        "SELECT log_id, avg(accel_z), stddev(accel_z), max(shock_fl), min(rpm_rr) "
        "FROM frames GROUP BY log_id",
    ),
    (
        "filter + count",
        "SELECT count(*) FROM frames WHERE abs(gyro_z) > 0.05 AND throttle_cmd > 0.2",
    ),
    ("top 10 by value", "SELECT log_id, t_ns, accel_z FROM frames ORDER BY accel_z DESC LIMIT 10"),
    (
        "join frames with logs",
        "SELECT l.split, count(*), avg(f.rpm_fl) FROM frames f JOIN logs l "
        "ON f.log_id = l.log_id GROUP BY l.split",
    ),
    (
        "group by a computed key",
        "SELECT CAST(t_ns / 1000000000 AS BIGINT) % 60 AS second, avg(accel_x) "
        "FROM frames GROUP BY second ORDER BY second",
    ),
    ("triplets by split", "SELECT split, avg(accel_z_std) FROM triplets GROUP BY split"),
]


def run(cmd):
    start = time.perf_counter()
    done = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if done.returncode != 0:
        sys.exit(f"{' '.join(cmd)} exited with {done.returncode}:\n{done.stderr}")
    return time.perf_counter() - start


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("old")
    parser.add_argument("new")
    parser.add_argument("--store", required=True)
    parser.add_argument("--logs", help="a folder of logs for the one-core ingest A/B")
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()

    commands = [(name, ["sql", sql, "--store", args.store]) for name, sql in QUERIES]
    scratch = tempfile.mkdtemp(prefix="profile-ab-")
    if args.logs:
        commands.append(("ingest --jobs 1", ["ingest", args.logs, "--jobs", "1", "-q"]))

    for name, rest in commands:
        times = {"old": [], "new": []}
        for _ in range(args.rounds):
            for which in ("old", "new"):
                binary = getattr(args, which)
                cmd = [binary] + rest
                if rest[0] == "ingest":
                    # One core for both, as in `make bench`; a fresh store each time.
                    store = f"{scratch}/{which}"
                    shutil.rmtree(store, ignore_errors=True)
                    cmd = ["taskset", "-c", "0"] + cmd + ["--store", store]
                times[which].append(run(cmd))
        old, new = statistics.median(times["old"]), statistics.median(times["new"])
        print(f"{name:28} old {old * 1000:9.1f} ms   new {new * 1000:9.1f} ms   new/old {new / old:5.2f}x")
        print(json.dumps({"command": name, "old_s": times["old"], "new_s": times["new"],
                          "median_ratio": new / old}), file=sys.stderr)
    shutil.rmtree(scratch, ignore_errors=True)


if __name__ == "__main__":
    main()
