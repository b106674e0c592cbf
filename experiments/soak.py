"""Soak test of the training loop's resume: a tiny-preset run killed with SIGKILL again and again.

    python experiments/soak.py                                   # 40 updates, kills until done
    python experiments/soak.py --num-updates 200 --json soak.json

1. An uninterrupted run (``--preset tiny --checkpoint-every 2 --updates-per-chunk 2``), with its
   resident memory (VmRSS) sampled every 0.2 s and read off at every metrics row.
2. The same run killed with ``kill -9`` at a random moment, resumed with ``--resume``, killed
   again, ... until it finishes. Each kill picks one of three moments: during start-up (imports,
   scene building, compilation), during a chunk of updates, or while a checkpoint is being
   written (the moment orbax's temporary checkpoint directory appears).
3. Checks: the killed run's final checkpoint equals the uninterrupted one's bitwise (every leaf of
   the whole training state), its metrics.csv holds every update exactly once with the same
   values (all columns but the timings), and the RSS of the uninterrupted run is flat once
   training runs (the median over the second half of its training time within 5 % + 20 MB of the
   first half's).

Exit status 0 when every check passes. All runs use one persistent compilation cache, so only the
first one compiles. docs/training.md ("Reliability") reports the figures.
"""

from __future__ import annotations

import argparse
import csv
import glob
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

TIMING_COLUMNS = ("wall_s", "steps_per_s")


def rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


class RssSampler(threading.Thread):
    """VmRSS of a process every ``period`` seconds: [(seconds since start, MB)]."""

    def __init__(self, pid: int, period: float = 0.2):
        super().__init__(daemon=True)
        self.pid, self.period, self.samples, self._halt = pid, period, [], threading.Event()

    def run(self):
        t0 = time.time()
        while not self._halt.is_set():
            r = rss_mb(self.pid)
            if r is None:
                break
            self.samples.append((time.time() - t0, r))
            time.sleep(self.period)

    def stop(self):
        self._halt.set()
        self.join()


def rows(run_dir: str) -> list[dict]:
    path = os.path.join(run_dir, "metrics.csv")
    if not os.path.exists(path):
        return []
    with open(path, newline="") as fh:
        return [r for r in csv.DictReader(fh) if r.get("update")]


def _text(path: str) -> str:
    with open(path, errors="replace") as fh:
        return fh.read()


def env_with_cache(cache: str) -> dict:
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=cache, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0", PYTHONUNBUFFERED="1")
    return env


def train_cmd(args, out: str, name: str | None = None, resume: str | None = None) -> list[str]:
    cmd = [sys.executable, "-m", "fsaavn_jax.train"]
    if resume:
        return cmd + ["--resume", resume]
    return cmd + ["--preset", "tiny", "--num-updates", str(args.num_updates), "--checkpoint-every", "2",
                  "--updates-per-chunk", "2", "--keep-checkpoints", "3", "--out", out, "--name", name]


def straight_run(args, out: str, env: dict) -> dict:
    """The uninterrupted run, with RSS read off at each metrics row."""
    log = open(os.path.join(out, "straight.log"), "w")
    t0 = time.time()
    proc = subprocess.Popen(train_cmd(args, out, "straight"), stdout=log, stderr=subprocess.STDOUT, env=env)
    sampler = RssSampler(proc.pid)
    sampler.start()
    at_row, seen, first_row_t = [], 0, None
    run_dir = os.path.join(out, "straight")
    while proc.poll() is None:
        n = len(rows(run_dir))
        if n > seen:
            seen = n
            if first_row_t is None:
                first_row_t = time.time() - t0
            at_row.append((int(rows(run_dir)[-1]["update"]), rss_mb(proc.pid)))
        time.sleep(0.05)
    sampler.stop()
    log.close()
    if proc.returncode != 0:
        raise SystemExit(f"the uninterrupted run failed ({proc.returncode}); see {out}/straight.log")
    at_row = [(u, r) for u, r in at_row if r is not None]
    # Flatness from every sample taken while training ran (after the first row: compilation and
    # the first chunk are done): the median of the second half of that time against the first.
    # The samples read off at each row alone are noisy: a row lands next to a checkpoint's save.
    t_first = next(t for t, _ in sampler.samples if t >= first_row_t) if first_row_t is not None else 0.0
    training = [(t, r) for t, r in sampler.samples if t >= t_first]
    mid = (training[0][0] + training[-1][0]) / 2
    first = float(np.median([r for t, r in training if t < mid]))
    second = float(np.median([r for t, r in training if t >= mid]))
    return dict(wall_s=round(time.time() - t0, 1), peak_rss_mb=round(max(r for _, r in sampler.samples), 1),
                rss_first_row_mb=round(at_row[0][1], 1), rss_last_row_mb=round(at_row[-1][1], 1),
                rss_median_first_half_mb=round(first, 1), rss_median_second_half_mb=round(second, 1),
                rss_growth_mb=round(second - first, 1), rss_samples=len(training), rss_at_rows=at_row)


def killed_run(args, out: str, env: dict, rng: random.Random) -> dict:
    """The run killed with SIGKILL at random moments and resumed until it completes."""
    run_dir = os.path.join(out, "killed")
    kills, segments, resumes = [], [], 0
    while True:
        # --resume once the run directory has its config.json; before that (killed in start-up)
        # the same command again.
        started = os.path.exists(os.path.join(run_dir, "config.json"))
        cmd = train_cmd(args, out, resume=run_dir) if started else train_cmd(args, out, "killed")
        log_path = os.path.join(out, f"killed-{len(segments)}.log")
        log = open(log_path, "w")
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        sampler = RssSampler(proc.pid)
        sampler.start()
        mode = None if len(kills) >= args.kills else rng.choice(("startup", "chunk", "save"))
        start_rows = len(rows(run_dir))
        t0 = time.time()
        if mode == "startup":
            time.sleep(rng.uniform(0.0, args.startup_s))
        elif mode == "chunk":  # after 0-2 more rows, a random moment into the next chunk
            want = start_rows + rng.randint(0, 2)
            while proc.poll() is None and len(rows(run_dir)) < want and time.time() - t0 < args.segment_timeout:
                time.sleep(0.02)
            time.sleep(rng.uniform(0.0, 1.5))
        elif mode == "save":  # the moment a checkpoint's temporary directory exists
            # Only once training runs: a previous kill's leftover temporary directory is removed
            # when the run opens its checkpoints, before it compiles.
            while proc.poll() is None and "compiling the training program... " not in _text(log_path) \
                    and time.time() - t0 < args.segment_timeout:
                time.sleep(0.02)
            while proc.poll() is None and time.time() - t0 < args.segment_timeout:
                if glob.glob(os.path.join(run_dir, "checkpoints", "*.orbax-checkpoint-tmp*")):
                    break
                time.sleep(0.005)
        if mode is not None and proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            kills.append(dict(mode=mode, after_s=round(time.time() - t0, 2), rows_before=start_rows))
        proc.wait()
        sampler.stop()
        log.close()
        segments.append(dict(returncode=proc.returncode, mode=mode,
                             peak_rss_mb=round(max((r for _, r in sampler.samples), default=0.0), 1)))
        if mode is None or proc.returncode == 0:
            if proc.returncode != 0:
                raise SystemExit(f"a resumed segment failed ({proc.returncode}); see {log_path}")
            if len(rows(run_dir)) and int(rows(run_dir)[-1]["update"]) >= args.num_updates:
                break
        resumes += 1
        if resumes > args.kills + 5:
            raise SystemExit("the killed run does not finish; see its logs")
    return dict(kills=kills, segments=segments)


def final_state(run_dir: str):
    from fsaavn_jax.checkpoint import Checkpointer

    import jax

    ck = Checkpointer(run_dir, create=False)
    try:
        update = ck.latest()
        return update, jax.tree_util.tree_leaves(ck.restore(update=update))
    finally:
        ck.close()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num-updates", type=int, default=40)
    ap.add_argument("--kills", type=int, default=10, help="SIGKILLs before the run is left to finish")
    ap.add_argument("--startup-s", type=float, default=12.0, help="a start-up kill lands within this many seconds")
    ap.add_argument("--segment-timeout", type=float, default=600.0)
    ap.add_argument("--seed", type=int, default=0, help="seed of the kill moments")
    ap.add_argument("--out", default=None, help="work directory (default: a temporary one, removed)")
    ap.add_argument("--json", default=None, help="write the figures here")
    args = ap.parse_args(argv)
    out = args.out or tempfile.mkdtemp(prefix="fsaavn-soak-")
    os.makedirs(out, exist_ok=True)
    env = env_with_cache(os.path.join(out, "xla-cache"))
    rng = random.Random(args.seed)

    t0 = time.time()
    straight = straight_run(args, out, env)
    killed = killed_run(args, out, env, rng)
    u_a, leaves_a = final_state(os.path.join(out, "straight"))
    u_b, leaves_b = final_state(os.path.join(out, "killed"))
    bitwise = u_a == u_b == args.num_updates and len(leaves_a) == len(leaves_b) and all(
        np.asarray(a).dtype == np.asarray(b).dtype and np.array_equal(np.asarray(a), np.asarray(b))
        for a, b in zip(leaves_a, leaves_b))
    ra, rb = rows(os.path.join(out, "straight")), rows(os.path.join(out, "killed"))
    updates_ok = [int(r["update"]) for r in rb] == list(range(2, args.num_updates + 1, 2))
    values_ok = len(ra) == len(rb) and all(
        {k: v for k, v in a.items() if k not in TIMING_COLUMNS} == {k: v for k, v in b.items() if k not in TIMING_COLUMNS}
        for a, b in zip(ra, rb))
    # Flat: the second half of training holds at most 5 % (+ 20 MB of allocator noise) more than the first.
    flat = straight["rss_growth_mb"] <= 0.05 * straight["rss_median_first_half_mb"] + 20.0
    report = dict(
        num_updates=args.num_updates, kills=len(killed["kills"]),
        kill_modes={m: sum(k["mode"] == m for k in killed["kills"]) for m in ("startup", "chunk", "save")},
        final_state_bitwise_equal=bool(bitwise), metrics_every_update_once=updates_ok,
        metrics_values_equal=values_ok, rss_flat=flat, straight=straight, killed=killed,
        total_wall_s=round(time.time() - t0, 1),
    )
    summary = {k: v for k, v in report.items() if k not in ("straight", "killed")}
    summary.update({k: v for k, v in straight.items() if k != "rss_at_rows"})
    summary["killed_segment_peak_rss_mb"] = [s["peak_rss_mb"] for s in killed["segments"]]
    print(json.dumps(summary, indent=2))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=2)
    if not args.out:
        shutil.rmtree(out, ignore_errors=True)
    ok = bitwise and updates_ok and values_ok and flat
    print("soak: " + ("PASS" if ok else "FAIL"))
    raise SystemExit(0 if ok else 1)


if __name__ == "__main__":
    main()
