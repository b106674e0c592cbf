"""Learning curves from runs' metrics.csv: SRT, SPLT and R_mean against env steps and wall-clock.

    python experiments/plot_learning.py RUN_OR_RESULT_DIR [...] --out docs/results/curves.png
        [--labels A B ...] [--smooth 10]

Each directory holds a metrics.csv (a run directory, or a row of docs/results/<protocol>/). The
training metrics of a chunk of updates are those of the episodes the chunk finished (train.py), so
they are noisy: each curve is a centred rolling mean over ``--smooth`` chunks; several seeds give
their mean and a band from the lowest to the highest seed. The top row is against env steps per
seed, the bottom row against the run's wall-clock (wall_s, the training loop's own clock, resumed
sittings added up).
"""

from __future__ import annotations

import argparse
import csv
import os

import numpy as np

METRICS = ("SRT", "SPLT", "R_mean")


def read_curves(path: str) -> dict[int, dict[str, np.ndarray]]:
    """seed -> column -> f64[rows] (update order) of ``path``/metrics.csv."""
    csv_path = os.path.join(path, "metrics.csv") if os.path.isdir(path) else path
    with open(csv_path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise ValueError(f"{csv_path} has no rows")
    out: dict[int, dict[str, list]] = {}
    for r in rows:
        d = out.setdefault(int(r["seed"]), {})
        for k, v in r.items():
            try:
                d.setdefault(k, []).append(float(v) if v != "" else np.nan)
            except ValueError:
                raise ValueError(f"{csv_path}: column {k} has a non-number {v!r}") from None
    curves = {}
    for seed, cols in out.items():
        order = np.argsort(cols["update"], kind="stable")
        curves[seed] = {k: np.asarray(v)[order] for k, v in cols.items()}
        if "wall_s" in curves[seed]:
            curves[seed]["wall_s"] = added_up(curves[seed]["wall_s"])
    return curves


def added_up(wall: np.ndarray) -> np.ndarray:
    """A run's wall-clock with its attempts added up. train.py continues wall_s when it resumes;
    files written before it did restart at 0 in each resumed attempt, so where the clock falls the
    earlier attempt's last value is added to the rest."""
    wall = np.asarray(wall, np.float64)
    if len(wall) < 2:
        return wall
    drops = np.flatnonzero(np.diff(wall) < 0) + 1
    offset = np.zeros_like(wall)
    for i in drops:
        offset[i:] += wall[i - 1]
    return wall + offset


def smooth(y: np.ndarray, window: int) -> np.ndarray:
    """Centred rolling mean over ``window`` points, ignoring NaN (chunks with no finished episode);
    a window longer than ``y`` is cut to its length (np.convolve's "same" would return the longer)."""
    window = min(window, len(y))
    if window <= 1:
        return y
    ok = np.isfinite(y)
    k = np.ones(window)
    num = np.convolve(np.where(ok, y, 0.0), k, mode="same")
    den = np.convolve(ok.astype(float), k, mode="same")
    return np.where(den > 0, num / np.maximum(den, 1), np.nan)


def plot(dirs, labels, out: str, window: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import EngFormatter

    fig, axes = plt.subplots(2, len(METRICS), figsize=(4.2 * len(METRICS), 6.4), squeeze=False)
    for d, label in zip(dirs, labels):
        curves = read_curves(d)
        seeds = sorted(curves)
        n = min(len(curves[s]["update"]) for s in seeds)
        steps = curves[seeds[0]]["env_steps"][:n]
        hours = np.mean([curves[s]["wall_s"][:n] for s in seeds], axis=0) / 3600
        for j, m in enumerate(METRICS):
            ys = np.stack([smooth(curves[s][m][:n], window) for s in seeds])
            mean = np.nanmean(ys, axis=0)
            for row, x in ((0, steps), (1, hours)):
                ax = axes[row, j]
                (line,) = ax.plot(x, mean, label=f"{label} ({len(seeds)} seed{'s' if len(seeds) > 1 else ''})")
                if len(seeds) > 1:
                    ax.fill_between(x, np.nanmin(ys, axis=0), np.nanmax(ys, axis=0), color=line.get_color(), alpha=0.2)
    for j, m in enumerate(METRICS):
        axes[0, j].set_title(f"training {m}")
        axes[0, j].set_xlabel("env steps per seed")
        axes[0, j].xaxis.set_major_formatter(EngFormatter(sep=""))  # 40k, 480k: no overlapping digits
        axes[1, j].set_xlabel("wall-clock of training (h)")
        for row in range(2):
            axes[row, j].grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"training curves (rolling mean over {window} chunks)", fontsize=10)
    fig.tight_layout()
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dirs", nargs="+", help="run directories or result rows holding metrics.csv")
    ap.add_argument("--labels", nargs="+", default=None, help="legend labels (default: the directory names)")
    ap.add_argument("--out", default="learning_curves.png", help="PNG to write")
    ap.add_argument("--smooth", type=int, default=10, help="rolling-mean window in chunks (default: 10)")
    args = ap.parse_args(argv)
    labels = args.labels or [os.path.basename(os.path.normpath(d)) for d in args.dirs]
    if len(labels) != len(args.dirs):
        ap.error(f"--labels: {len(labels)} labels for {len(args.dirs)} directories")
    for d in args.dirs:
        p = os.path.join(d, "metrics.csv") if os.path.isdir(d) else d
        if not os.path.exists(p):
            ap.error(f"{p} does not exist")
    plot(args.dirs, labels, args.out, args.smooth)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
