"""Machine description, summary JSON, the BENCHMARKS.md table and PCK plots."""
from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import shlex
import subprocess
import sys

import numpy as np

ACCURACY_TABLE = ("accuracy", "Matching accuracy (geodesic error x100)",
                  ["dataset", "method", "protocol", "pairs", "mean error x100", "median s/pair",
                   "peak RSS MB", "date", "git", "machine", "command"])


def machine_description() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for ln in fh:
                if ln.startswith("model name"):
                    cpu = ln.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    mem = ""
    try:
        with open("/proc/meminfo") as fh:
            kb = int(fh.readline().split()[1])
            mem = f", {kb / 2**20:.0f} GiB"
    except (OSError, ValueError, IndexError):
        pass
    import torch

    dev = "cpu"
    if torch.cuda.is_available():
        dev = torch.cuda.get_device_name(0)
    return f"{cpu}, {os.cpu_count()} cores{mem}, {dev}, torch {torch.__version__}"


def command_line() -> str:
    """The running command as a shell line (``diffumatch`` and its quoted arguments), for the
    tables' command column."""
    return "diffumatch " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def git_revision(cwd: str | None = None) -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=cwd, capture_output=True,
                             text=True, timeout=10)
        rev = out.stdout.strip() or "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=cwd,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return rev + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def today() -> str:
    return _dt.datetime.now().strftime("%Y-%m-%d %H:%M")


def peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def append_row(md_path: str, table: tuple, cells: list) -> None:
    """Append a row to a managed table of BENCHMARKS.md, creating file and table as needed.

    Args:
        table: (id, section title, column names); rows live between
            ``<!-- bench:<id>:start -->`` and ``<!-- bench:<id>:end -->`` markers.
    """
    table_id, title, columns = table
    start, end = f"<!-- bench:{table_id}:start -->", f"<!-- bench:{table_id}:end -->"
    text = ""
    if os.path.exists(md_path):
        with open(md_path) as fh:
            text = fh.read()
    if start not in text:
        header = "| " + " | ".join(columns) + " |\n|" + "---|" * len(columns) + "\n"
        text = (text or "# Benchmarks\n").rstrip("\n") + f"\n\n## {title}\n\n{start}\n{header}{end}\n"
    head, tail = text.split(end, 1)
    text = head + "| " + " | ".join(str(c) for c in cells) + " |\n" + end + tail
    os.makedirs(os.path.dirname(os.path.abspath(md_path)), exist_ok=True)
    with open(md_path, "w") as fh:
        fh.write(text)


def append_accuracy_row(md_path: str, summary: dict, command: str) -> None:
    """One row of the accuracy table for a ``bench`` summary."""
    append_row(md_path, ACCURACY_TABLE, [
        summary["dataset"], summary["method"], summary["protocol"], summary["n_pairs"],
        f"{summary['mean_error_x100']:.2f}", f"{summary['median_seconds_per_pair']:.2f}",
        f"{summary.get('peak_rss_mb', float('nan')):.0f}", summary["date"], summary["git_rev"],
        summary["machine"], f"`{command}`"])


SNAPSHOT_TABLE = ("zeroshot-snapshots", "Zero-shot: error of the raw / masked map after N steps (issue 5)",
                  ["dataset", "method", "protocol", "pairs", "after N steps: raw / masked", "final refined to 128",
                   "final (reported)", "date", "git", "command"])


def append_snapshot_row(md_path: str, summary: dict, command: str) -> None:
    """One row of the zero-shot snapshot table (``bench --snapshot-eval``)."""
    snaps = summary.get("snapshot_mean_error_x100") or {}
    steps = sorted({int(k.split("-")[0]) for k in snaps})
    cells = ", ".join(f"{n}: {snaps.get(f'{n}-raw', float('nan')):.2f} / {snaps.get(f'{n}-masked', float('nan')):.2f}"
                      for n in steps)
    append_row(md_path, SNAPSHOT_TABLE, [
        summary["dataset"], summary["method"], summary["protocol"], summary["n_pairs"], cells,
        f"{summary.get('final_k128_mean_error_x100', float('nan')):.2f}", f"{summary['mean_error_x100']:.2f}",
        summary["date"], summary["git_rev"], f"`{command}`"])


ALIGN_TABLE = ("alignment", "Alignment: chosen source rotation vs the ground-truth rigid fit (issue 7)",
               ["dataset", "method", "protocol", "pairs", "wrong picks (> 30 deg)", "median angle error (deg)",
                "median alignment s", "mean error x100", "date", "git", "command"])


def append_alignment_row(md_path: str, summary: dict, command: str) -> None:
    """One row of the alignment table (``bench --align auto``; the angle needs ground truth)."""
    append_row(md_path, ALIGN_TABLE, [
        summary["dataset"], summary["method"], summary["protocol"], summary["n_pairs"],
        summary["align_wrong_pairs"], f"{summary['align_median_error_deg']:.1f}",
        f"{summary.get('median_align_seconds', float('nan')):.2f}", f"{summary['mean_error_x100']:.2f}",
        summary["date"], summary["git_rev"], f"`{command}`"])


MIRROR_TABLE = ("mirror", "Mirror check: mirrored maps detected and restored (issue 7)",
                ["dataset", "method", "protocol", "pairs", "method's maps fixed by the check",
                 "probe: mirrored maps detected / restored", "error x100: method / mirrored / after the check",
                 "date", "git", "command"])


def append_mirror_row(md_path: str, summary: dict, command: str) -> None:
    """One row of the mirror-check table (``bench --mirror-probe``, or a run the check changed)."""
    probe = summary.get("mirror_probe")
    n = summary["n_pairs"]
    append_row(md_path, MIRROR_TABLE, [
        summary["dataset"], summary["method"], summary["protocol"], n, summary.get("mirror_fixed_pairs", 0),
        f"{probe['detected_pairs']} / {probe['restored_pairs']} of {n}" if probe else "-",
        (f"{probe['mean_error_method_x100']:.2f} / {probe['mean_error_mirrored_x100']:.2f} / "
         f"{summary['mean_error_x100']:.2f}") if probe else f"- / - / {summary['mean_error_x100']:.2f}",
        summary["date"], summary["git_rev"], f"`{command}`"])


PRIOR_TRAINING_TABLE = ("prior-training", "Prior training runs (issue 3)",
                        ["data", "maps", "shapes", "data s", "params", "steps", "train s", "final loss",
                         "held-out loss", "date", "machine", "command"])


def append_prior_training_row(md_path: str, data_stats: dict, train_stats: dict, label: str, command: str) -> None:
    """One row of the prior-training table (``train-prior --docs``): the data set's and the run's statistics."""
    append_row(md_path, PRIOR_TRAINING_TABLE, [
        label, data_stats.get("n_maps", "?"), data_stats.get("n_shapes", "?"),
        f"{float(data_stats.get('seconds', float('nan'))):.0f}", train_stats["n_parameters"], train_stats["steps"],
        f"{train_stats['seconds']:.0f}", f"{train_stats['final_train_loss']:.4f}",
        f"{train_stats['heldout_loss']:.4f}", today(), machine_description(), f"`{command}`"])


def write_json(path: str, obj) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as fh:
        json.dump(obj, fh, indent=2)
        fh.write("\n")


def plot_pck(path: str, curves: dict, thresholds: np.ndarray, title: str) -> None:
    """Save a PCK plot: ``curves`` maps a label to fractions at ``thresholds``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4), dpi=120)
    for label, fr in curves.items():
        ax.plot(thresholds, fr, label=label)
    ax.set_xlabel("geodesic error / sqrt(area)")
    ax.set_ylabel("fraction of landmarks")
    ax.set_ylim(0, 1)
    ax.set_xlim(thresholds[0], thresholds[-1])
    ax.grid(alpha=0.3)
    ax.set_title(title)
    ax.legend(loc="lower right")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
