"""The figures every run reports: moves, moves/s, progress p, success rate, library size.

``MetricsLog`` appends one JSON object per line (JSONL) to a run folder's ``metrics.jsonl``;
``progress_line`` formats the live line people watch; ``plot_progress`` draws the paper's
Fig. 4 (progress p against moves) for one or several runs on one plot.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any, Iterable


class MetricsLog:
    """JSONL metrics, flushed per record so a killed run keeps what it logged."""

    def __init__(self, path: str | Path | None):
        self.path = Path(path) if path else None
        self._f = None
        if self.path:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "a", encoding="utf-8")
        self.rows: list[dict[str, Any]] = []

    def write(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        if self._f:
            self._f.write(json.dumps(row, separators=(",", ":")) + "\n")
            self._f.flush()

    def close(self) -> None:
        if self._f:
            self._f.close()
            self._f = None


def read_jsonl(path: str | Path) -> list[dict[str, Any]]:
    with open(path, encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]


def progress_line(row: dict[str, Any]) -> str:
    parts = [f"moves {row['moves']:>9,}", f"moves/s {row.get('moves_per_s', 0):>7,.0f}", f"p {row['p']:6.2f}"]
    if row.get("pool"):  # one p for every World: theirs would repeat it
        parts.append(f"(pool: n_s {row['pool_n_s']:>3} of the last 100 moves)")
    elif "p_workers" in row:
        parts.append("[" + " ".join(f"{p:5.1f}" for p in row["p_workers"]) + "]")
    parts.append(f"success {row.get('success_rate', 0) * 100:5.1f}%")
    if "library" in row:
        parts.append(f"library {row['library']:>7,} seq")
    if row.get("restarts"):
        parts.append(f"restarts {row['restarts']}")
    return "  ".join(parts)


class ProgressPrinter:
    """A live progress line on a terminal, plain lines every ``interval`` s elsewhere."""

    def __init__(self, stream=None, interval: float = 2.0, quiet: bool = False):
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.interval = interval
        self.quiet = quiet
        self._last = 0.0

    def __call__(self, row: dict[str, Any], force: bool = False) -> None:
        now = time.monotonic()
        if self.quiet or (not force and now - self._last < self.interval):
            return
        self._last = now
        end = "\r" if self.tty and not force else "\n"
        self.stream.write(progress_line(row) + ("\x1b[K" if self.tty else "") + end)
        self.stream.flush()


def plot_progress(runs: dict[str, Iterable[dict[str, Any]]], path: str | Path, title: str = "", x: str = "moves") -> Path:
    """The paper's Fig. 4: progress p against moves (or ``x``), one line per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    for label, rows in runs.items():
        rows = list(rows)
        ax.plot([r[x] for r in rows], [r["p"] for r in rows], label=label, lw=1.4)
    ax.set_xlabel({"moves": "moves", "seconds": "wall time (s)"}.get(x, x))
    ax.set_ylabel("progress p")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.set_title(title or "Progress of the robot performance over time (Fig. 4)")
    if len(runs) > 1:
        ax.legend()
    return save_figure(fig, path)


def save_figure(fig, path: str | Path) -> Path:
    """Lay out, write (making the folder) and close a matplotlib figure."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
