"""Run logs: scalar metrics to TensorBoard and CSV, success-rate plots, camera videos.

A shell helper (it does I/O). Files it writes in a run directory (see `mjx_reach.checkpoint`):

- `<logdir>/metrics.csv`: one row per `MetricsLogger.log` call, a `step` column first, then the
  metric keys (`train/critic_loss`, `eval/success_rate`, ...) in the order first seen; a cell is
  empty where a row did not log that key.
- `<logdir>/events.out.tfevents.*`: the same scalars for TensorBoard (tensorboardX).
- PNG plots (`plot_success`, like the paper's success-rate-over-episodes figures) and MP4/GIF
  videos (`write_video`) wherever the caller asks.
"""

from __future__ import annotations

import csv
import errno
import io
import math
import os
import tempfile
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TextIO

import jax
import numpy as np

PathLike = str | os.PathLike

CSV_NAME = "metrics.csv"
STEP_COLUMN = "step"
MIN_VIDEO_HEIGHT = 256
VIDEO_SUFFIXES = (".mp4", ".gif")


class MetricsLogger:
    """Writes scalar metrics to TensorBoard and appends them to `<logdir>/metrics.csv`.

    Each `log` call is flushed to both files, so a crash loses nothing already logged. Use it as a
    context manager (or call `close()`).

    Args:
        logdir: the run directory (created if missing).
        resume_step: None for a fresh run, which refuses to append to an existing non-empty
            `metrics.csv`. When resuming from the checkpoint at `resume_step`, the CSV keeps its
            rows with `step <= resume_step` (the later ones are dropped, they will be logged again)
            and is appended to; TensorBoard is told to discard events after `resume_step` too.
        tensorboard: also write TensorBoard event files.

    Raises:
        FileExistsError: a fresh run (`resume_step=None`) would append to an old `metrics.csv`.
    """

    def __init__(
        self, logdir: PathLike, *, resume_step: int | None = None, tensorboard: bool = True
    ):
        self.logdir = Path(logdir)
        self.logdir.mkdir(parents=True, exist_ok=True)
        self.csv_path = self.logdir / CSV_NAME
        self._columns: list[str] = []
        if resume_step is None:
            if self.csv_path.exists() and self.csv_path.stat().st_size > 0:
                raise FileExistsError(
                    f"{self.csv_path} already exists and this is a fresh run. Fix: pass "
                    "resume_step=<restored step> when resuming, or clear the run directory "
                    "(mjx_reach.run_dir.prepare_run_dir(logdir, overwrite=True))."
                )
        elif self.csv_path.exists():
            header, rows = _read_csv(self.csv_path)
            kept = [row for row in rows if _row_step(row) is not None]
            kept = [row for row in kept if _row_step(row) <= resume_step]
            _write_csv(self.csv_path, header, kept)
            self._columns = header
        self._file: TextIO = open(self.csv_path, "a", newline="")  # noqa: SIM115 (closed in close)
        self._writer = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            purge = None if resume_step is None else resume_step + 1
            self._writer = SummaryWriter(str(self.logdir), purge_step=purge)

    def log(self, step: int, metrics: Mapping[str, Any]) -> None:
        """Log scalar `metrics` (floats, or 0-d/1-element numpy or jax arrays) at `step`.

        A key not seen before adds a CSV column: the file is rewritten once with the wider
        header, earlier rows get empty cells there.

        Raises:
            ValueError: a value is not a scalar, or a key is named `step`.
        """
        if STEP_COLUMN in metrics:
            raise ValueError(f"'{STEP_COLUMN}' is the CSV's step column; rename that metric.")
        # One device_get for all values; a list keeps the caller's key order (a dict would sort).
        host = jax.device_get(list(metrics.values()))
        values = {key: _scalar(key, value) for key, value in zip(metrics, host, strict=True)}
        step = int(step)
        new = [key for key in values if key not in self._columns]
        if new:
            self._widen([*(self._columns or [STEP_COLUMN]), *new])
        row = {STEP_COLUMN: str(step), **{key: str(value) for key, value in values.items()}}
        self._file.write(_csv_line([row.get(column, "") for column in self._columns]))
        self._file.flush()
        if self._writer is not None:
            for key, value in values.items():
                self._writer.add_scalar(key, float(value), step)
            self._writer.flush()

    def close(self) -> None:
        """Flush and close both files."""
        if not self._file.closed:
            self._file.close()
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> MetricsLogger:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _widen(self, columns: list[str]) -> None:
        """Rewrite the CSV with a wider header (earlier rows keep their values)."""
        self._file.close()
        rows = _read_csv(self.csv_path)[1] if self._columns else []
        _write_csv(self.csv_path, columns, rows)
        self._columns = columns
        self._file = open(self.csv_path, "a", newline="")  # noqa: SIM115 (closed in close)


SEED_COLUMNS = (
    "episodes",
    "episode/success_rate",
    "episode/final_distance",
    "eval/success_rate",
    "eval/final_distance",
)
"""The metrics a run of several seeds also logs per seed, as `<key>/seed<k>` columns."""


def seed_summary(
    metrics: Mapping[str, Any], per_seed: Sequence[str] = SEED_COLUMNS
) -> dict[str, float]:
    """Scalars of the metrics of N agents (every value an (N,) array): each key's mean over the
    agents that have a value (a held agent's step means are NaN, `training.hold_finished`) and,
    if N > 1, `<key>/seed<k>` for each key in `per_seed` (their spread is what `plot_success`
    shades)."""
    values = {key: np.asarray(value, np.float64).reshape(-1) for key, value in metrics.items()}
    summary = {key: _mean_of_present(v) for key, v in values.items()}
    for key in per_seed:
        if key in values and values[key].size > 1:
            summary.update({f"{key}/seed{k}": float(v) for k, v in enumerate(values[key])})
    return summary


def _mean_of_present(values: np.ndarray) -> float:
    present = values[~np.isnan(values)]
    return float(np.mean(present)) if present.size else float("nan")


def seed_spread(rates: np.ndarray) -> str:
    """`91.0%`, or for several seeds their mean and range: `91.0% (84.2-97.1%, 3 seeds)`."""
    rates = np.asarray(rates).reshape(-1)
    if rates.size == 1:
        return f"{float(rates[0]):.1%}"
    return f"{rates.mean():.1%} ({rates.min():.1%}-{rates.max():.1%}, {rates.size} seeds)"


def seed_values(columns: Mapping[str, np.ndarray], key: str) -> np.ndarray | None:
    """(rows, N) of the `<key>/seed<k>` columns of a read metrics CSV; None if it has none."""
    present = []
    while f"{key}/seed{len(present)}" in columns:
        present.append(columns[f"{key}/seed{len(present)}"])
    return np.stack(present, axis=1) if present else None


def read_metrics(csv_path: PathLike) -> dict[str, np.ndarray]:
    """The columns of a metrics CSV as float arrays (NaN where a row left a cell empty)."""
    header, rows = _read_csv(Path(csv_path))
    return {
        column: np.array([_to_float(row.get(column, "")) for row in rows], np.float64)
        for column in header
    }


def plot_success(
    csv_path: PathLike | Mapping[str, PathLike],
    out_png: PathLike,
    x: str = "episodes",
    y: str = "success_rate",
    title: str = "Success rate",
) -> Path:
    """Plot `y` over `x` from a metrics CSV (several runs: a mapping label -> CSV) as a PNG.

    `x` and `y` name CSV columns, exactly or by their last part (`"success_rate"` finds
    `eval/success_rate` if only one column ends that way). Rows missing either value are skipped.
    A run of several seeds (`<y>/seed<k>` columns, `seed_summary`) is drawn as its mean with the
    min-max over seeds shaded.
    Uses Matplotlib's Agg canvas directly, so no GUI and no global pyplot state.

    Returns:
        The PNG's path.

    Raises:
        ValueError: a column is missing or ambiguous, or a CSV has no row with both values.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    runs = dict(csv_path) if isinstance(csv_path, Mapping) else {None: csv_path}
    figure = Figure(figsize=(6.0, 4.0), dpi=120)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    x_name = y_name = ""
    all_y = []
    for label, path in runs.items():
        columns = read_metrics(path)
        x_name, y_name = _column(columns, x, path), _column(columns, y, path)
        xs, ys = columns[x_name], columns[y_name]
        keep = np.isfinite(xs) & np.isfinite(ys)
        if not keep.any():
            raise ValueError(f"{path} has no row with both {x_name} and {y_name}.")
        line = axes.plot(xs[keep], ys[keep], marker="o", markersize=3, linewidth=1.5, label=label)
        all_y.append(ys[keep])
        seeds = seed_values(columns, y_name)
        if seeds is not None:
            low, high = np.nanmin(seeds[keep], axis=1), np.nanmax(seeds[keep], axis=1)
            axes.fill_between(xs[keep], low, high, color=line[0].get_color(), alpha=0.2, lw=0)
    values = np.concatenate(all_y)
    if values.min() >= 0.0 and values.max() <= 1.0:  # a rate: show the whole [0, 1] range
        axes.set_ylim(-0.02, 1.02)
    axes.set_xlabel(x_name)
    axes.set_ylabel(y_name)
    axes.set_title(title)
    axes.grid(True, alpha=0.3)
    if len(runs) > 1:
        axes.legend()
    figure.tight_layout()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, format="png")
    return out


def check_output_file(
    path: PathLike, flag: str, overwrite: bool = False, suffixes: Sequence[str] | None = None
) -> None:
    """Refuse, before any work starts, an output file that could not be written at the end.

    Nothing is created: the nearest existing folder of `path` gets a probe file that is gone at
    once (as root, `os.access` says yes even to read-only mounts and /proc).

    Args:
        path: the file a command will write.
        flag: the command's flag of it (`--video`, `--out`), named by the messages.
        overwrite: an existing file may be replaced.
        suffixes: the allowed endings (lower case, e.g. `VIDEO_SUFFIXES`); None: any.

    Raises:
        ValueError: a suffix not allowed, or a folder that cannot be made or written.
        FileExistsError: `path` is a folder, or exists and `overwrite` is off.
    """
    path = Path(path)
    if suffixes is not None and path.suffix.lower() not in suffixes:
        raise ValueError(f"{flag} {path} must end in {' or '.join(suffixes)}")
    if path.is_dir():
        raise FileExistsError(f"{flag} {path} is a folder; name the file to write")
    if path.exists() and not overwrite:
        raise FileExistsError(f"{flag} {path} exists; pass --overwrite to replace it")
    folder = path.absolute().parent
    while not folder.exists():  # the folders that are missing will be made
        folder = folder.parent
    try:
        if not folder.is_dir():
            raise NotADirectoryError(errno.ENOTDIR, "not a folder")
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as e:
        raise ValueError(
            f"{flag} {path} cannot be written ({folder}: {e.strerror or type(e).__name__}). Fix: "
            "choose a folder you can write to."
        ) from e


def tile_frames(frames: Any) -> np.ndarray:
    """Cameras side by side, upscaled (nearest) by an integer factor to >= 256 px high.

    Args:
        frames: (T, C, H, W, 3) uint8, C cameras (e.g. front, wrist), numpy or jax.

    Returns:
        (T, H * k, C * W * k, 3) uint8 with k = ceil(256 / H).

    Raises:
        ValueError: wrong rank, a last axis other than 3, an empty axis, or a dtype not uint8.
    """
    frames = np.asarray(frames)
    if frames.ndim != 5 or frames.shape[-1] != 3 or 0 in frames.shape:
        raise ValueError(
            f"frames must be (T, C, H, W, 3) with T, C, H, W >= 1 (time, camera, height, width, "
            f"RGB), got shape {frames.shape}. A single camera is (T, 1, H, W, 3)."
        )
    if frames.dtype != np.uint8:
        raise ValueError(
            f"frames must be uint8 (0-255), got {frames.dtype}. Fix: convert floats in [0, 1] "
            "with (x * 255).round().astype(np.uint8)."
        )
    t, c, h, w, _ = frames.shape
    tiled = frames.transpose(0, 2, 1, 3, 4).reshape(t, h, c * w, 3)  # (T, H, C*W, 3)
    k = max(1, math.ceil(MIN_VIDEO_HEIGHT / h))
    return tiled.repeat(k, axis=1).repeat(k, axis=2)


def write_video(frames: Any, path: PathLike, fps: int = 20) -> Path:
    """Write camera frames as a video: MP4 (H.264 via imageio-ffmpeg), or GIF for a `.gif` path.

    The cameras are tiled side by side and upscaled (`tile_frames`). For MP4, odd sizes are
    padded with one black row/column (H.264 needs even sizes) rather than rescaled.

    Args:
        frames: (T, C, H, W, 3) uint8 of C cameras, e.g. front | wrist.
        path: ending in `.mp4` (the default choice) or `.gif` (Pillow, larger files).
        fps: frames per second.

    Returns:
        The file's path.

    Raises:
        ValueError: bad frames (see `tile_frames`), fps, or suffix.
        RuntimeError: MP4 asked for but imageio/imageio-ffmpeg are not installed.
    """
    tiled = tile_frames(frames)
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    out = Path(path)
    suffix = out.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ValueError(f"Video path must end in .mp4 or .gif, got {out.name!r}.")
    out.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".gif":
        _write_gif(tiled, out, fps)
        return out
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401 (the ffmpeg binary imageio uses)
    except ImportError as e:
        raise RuntimeError(
            "Writing MP4 needs imageio and imageio-ffmpeg (pip install imageio imageio-ffmpeg); "
            "or pass a .gif path to write a GIF with Pillow."
        ) from e
    _, h, w, _ = tiled.shape
    tiled = np.pad(tiled, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)))
    # JAX warns on any os.fork; starting ffmpeg forks and at once execs a binary (no Python runs
    # in the child), which is safe, so that one warning is silenced here.
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", r"os\.fork\(\) was called", RuntimeWarning)
        # macro_block_size=1: no rescale to multiples of 16, which would blur the nearest upscale.
        with imageio.get_writer(
            out, fps=fps, codec="libx264", quality=8, macro_block_size=1, pixelformat="yuv420p"
        ) as writer:
            for frame in tiled:
                writer.append_data(frame)
    return out


# --- helpers -------------------------------------------------------------------------------------


def _write_gif(tiled: np.ndarray, out: Path, fps: int) -> None:
    from PIL import Image

    print(f"write_video: writing {out} as a GIF with Pillow (use a .mp4 path for smaller files).")
    images = [Image.fromarray(frame) for frame in tiled]
    # GIF stores durations in 10 ms units; loop=0 repeats forever.
    images[0].save(out, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)


def _scalar(key: str, value: Any) -> np.generic:
    """A 1-element number as a numpy scalar, ints and floats in their own dtype (float32 prints
    as 0.1, not 0.10000000149011612); bools and bfloat16 become float64."""
    array = np.asarray(value)
    if array.size == 1 and array.dtype.kind in "iuf":
        return array.reshape(())[()]
    try:
        if array.size == 1 and array.dtype.kind not in "OSUMm":
            return np.float64(array.astype(np.float64).reshape(()))
    except (TypeError, ValueError):
        pass
    raise ValueError(
        f"Metric {key!r} must be a number (or a 1-element array), got {type(value).__name__} "
        f"with shape {array.shape} and dtype {array.dtype}."
    )


def _csv_line(cells: Sequence[str]) -> str:
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerow(cells)
    return buffer.getvalue()


def _read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    """Header and the well-formed rows (a row cut short by a crash is dropped)."""
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, [])
        rows = [
            dict(zip(header, cells, strict=True)) for cells in reader if len(cells) == len(header)
        ]
    return header, rows


def _write_csv(path: Path, header: list[str], rows: list[dict[str, str]]) -> None:
    """Rewrite a CSV atomically (a crash leaves the old file or the new one, never half)."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        f.write(_csv_line(header))
        for row in rows:
            f.write(_csv_line([row.get(column, "") for column in header]))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _row_step(row: Mapping[str, str]) -> int | None:
    try:
        return int(float(row.get(STEP_COLUMN, "")))
    except ValueError:
        return None


def _to_float(cell: str) -> float:
    try:
        return float(cell)
    except ValueError:
        return math.nan


def _column(columns: Mapping[str, np.ndarray], name: str, path: PathLike) -> str:
    if name in columns:
        return name
    matches = [c for c in columns if c.rsplit("/", 1)[-1] == name]
    if len(matches) == 1:
        return matches[0]
    found = "several: " + ", ".join(matches) if matches else "none"
    raise ValueError(
        f"{path}: no single column {name!r} (matches: {found}); columns are {list(columns)}."
    )
