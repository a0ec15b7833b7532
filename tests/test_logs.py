"""Metrics CSV + TensorBoard (fresh, new keys, resume), success plots, camera videos."""

import struct
import warnings
from pathlib import Path

import imageio.v2 as imageio
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image
from tensorboardX.proto.event_pb2 import Event

from mjx_reach.logs import (
    MetricsLogger,
    plot_success,
    read_metrics,
    seed_summary,
    tile_frames,
    write_video,
)


def read_events(logdir: Path) -> list[Event]:
    """All events of all TensorBoard files in `logdir`, file by file (TFRecord framing)."""
    events = []
    for path in sorted(logdir.glob("events.out.tfevents.*")):
        data = path.read_bytes()
        offset = 0
        while offset < len(data):
            (length,) = struct.unpack("<Q", data[offset : offset + 8])
            offset += 12  # length, its crc
            events.append(Event.FromString(data[offset : offset + length]))
            offset += length + 4  # data, its crc
    return events


def scalars(events: list[Event]) -> list[tuple[int, str, float]]:
    return [(e.step, v.tag, v.simple_value) for e in events for v in e.summary.value]


def csv_lines(logdir: Path) -> list[str]:
    return (logdir / "metrics.csv").read_text().splitlines()


def test_csv_and_tensorboard(tmp_path):
    with MetricsLogger(tmp_path) as logger:
        logger.log(1, {"train/critic_loss": 0.5, "eval/success_rate": jnp.float32(0.1)})
        # Flushed at once: readable before close.
        assert csv_lines(tmp_path) == ["step,train/critic_loss,eval/success_rate", "1,0.5,0.1"]
        logger.log(2, {"train/critic_loss": np.float64(0.25), "eval/success_rate": jnp.array([1])})
    assert csv_lines(tmp_path)[1:] == ["1,0.5,0.1", "2,0.25,1"]
    logged = scalars(read_events(tmp_path))
    assert (1, "train/critic_loss", 0.5) in logged
    assert (2, "eval/success_rate", 1.0) in logged
    assert len(logged) == 4


def test_new_keys_widen_the_header(tmp_path):
    with MetricsLogger(tmp_path, tensorboard=False) as logger:
        logger.log(1, {"a": 1.0})
        logger.log(2, {"b": 2.0})
        logger.log(3, {"a": 3.0, "b": 4.0})
    assert csv_lines(tmp_path) == ["step,a,b", "1,1.0,", "2,,2.0", "3,3.0,4.0"]
    columns = read_metrics(tmp_path / "metrics.csv")
    np.testing.assert_array_equal(columns["step"], [1, 2, 3])
    np.testing.assert_array_equal(columns["b"], [np.nan, 2.0, 4.0])


def test_resume_drops_rows_after_the_checkpoint(tmp_path):
    with MetricsLogger(tmp_path) as logger:
        for step in range(1, 6):
            logger.log(step, {"x": float(step)})
    with open(tmp_path / "metrics.csv", "a") as f:
        f.write("6,6.0,extra,cells\n7")  # a crash mid-write: malformed rows
    with MetricsLogger(tmp_path, resume_step=3) as logger:
        assert [line.split(",")[0] for line in csv_lines(tmp_path)] == ["step", "1", "2", "3"]
        logger.log(4, {"x": 40.0, "y": 1.0})
    assert csv_lines(tmp_path) == ["step,x,y", "1,1.0,", "2,2.0,", "3,3.0,", "4,40.0,1.0"]
    # TensorBoard is told to drop the old run's events after step 3.
    events = read_events(tmp_path)
    purges = [e.step for e in events if e.HasField("session_log") and e.session_log.status == 1]
    assert purges == [4]
    assert (4, "x", 40.0) in scalars(events)


def test_fresh_run_refuses_an_old_csv(tmp_path):
    with MetricsLogger(tmp_path, tensorboard=False) as logger:
        logger.log(1, {"x": 1.0})
    with pytest.raises(FileExistsError, match="resume_step"):
        MetricsLogger(tmp_path)


def test_bad_metrics(tmp_path):
    with MetricsLogger(tmp_path, tensorboard=False) as logger:
        with pytest.raises(ValueError, match="'x' must be a number"):
            logger.log(1, {"x": np.zeros(3)})
        with pytest.raises(ValueError, match="must be a number"):
            logger.log(1, {"x": "high"})
        with pytest.raises(ValueError, match="step"):
            logger.log(1, {"step": 1.0})


def write_success_csv(logdir: Path, rate: float) -> Path:
    with MetricsLogger(logdir, tensorboard=False) as logger:
        for i in range(1, 11):
            logger.log(i * 100, {"env/episodes": i * 10.0, "train/loss": 1.0 / i})
            if i % 2 == 0:
                logger.log(i * 100, {"env/episodes": i * 10.0, "eval/success_rate": rate * i / 10})
    return logdir / "metrics.csv"


def test_plot_success(tmp_path):
    csv_path = write_success_csv(tmp_path / "a", 1.0)
    out = plot_success(csv_path, tmp_path / "plots" / "success.png", title="Reach")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with Image.open(out) as image:
        assert image.format == "PNG" and image.size == (720, 480)
    runs = {"curl": csv_path, "state": write_success_csv(tmp_path / "b", 0.5)}
    assert plot_success(runs, tmp_path / "both.png").stat().st_size > 0
    with pytest.raises(ValueError, match="no single column 'reward'"):
        plot_success(csv_path, tmp_path / "x.png", y="reward")


def camera_frames(t=6, h=16, w=20) -> np.ndarray:
    """(T, 2, H, W, 3): a red front camera, a blue wrist camera, a moving white pixel."""
    frames = np.zeros((t, 2, h, w, 3), np.uint8)
    frames[:, 0, ..., 0] = 200
    frames[:, 1, ..., 2] = 200
    for i in range(t):
        frames[i, 0, i % h, i % w] = 255
    return frames


def test_tile_frames():
    frames = camera_frames()
    tiled = tile_frames(frames)
    assert tiled.shape == (6, 256, 640, 3) and tiled.dtype == np.uint8  # 16x nearest
    np.testing.assert_array_equal(tiled[:, ::16, :320:16], frames[:, 0])  # front on the left
    np.testing.assert_array_equal(tiled[:, ::16, 320::16], frames[:, 1])  # wrist on the right
    assert tile_frames(np.zeros((1, 1, 300, 10, 3), np.uint8)).shape == (1, 300, 10, 3)


# Reading an MP4 back starts ffmpeg, so JAX warns about os.fork; write_video itself does not.
READS_MP4 = pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")


@READS_MP4
def test_write_mp4(tmp_path):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        path = write_video(camera_frames(), tmp_path / "videos" / "episode.mp4", fps=20)
    assert not [w for w in caught if "fork" in str(w.message)]
    with imageio.get_reader(path) as reader:
        assert reader.get_meta_data()["fps"] == 20
        frames = [frame for frame in reader]
    assert len(frames) == 6
    assert frames[0].shape == (256, 640, 3)
    # H.264 is lossy: compare the cameras' mean colours.
    front, wrist = (
        frames[0][:, :320].reshape(-1, 3).mean(0),
        frames[0][:, 320:].reshape(-1, 3).mean(0),
    )
    np.testing.assert_allclose(front, [200, 0, 0], atol=12)
    np.testing.assert_allclose(wrist, [0, 0, 200], atol=12)


@READS_MP4
def test_write_mp4_pads_odd_sizes(tmp_path):
    frames = np.full((3, 1, 100, 33, 3), 128, np.uint8)  # 3x: 300 x 99
    with imageio.get_reader(write_video(frames, tmp_path / "odd.mp4")) as reader:
        shapes = {frame.shape for frame in reader}
    assert shapes == {(300, 100, 3)}


def test_write_gif(tmp_path, capsys):
    path = write_video(camera_frames(t=4), tmp_path / "episode.gif", fps=10)
    assert "GIF" in capsys.readouterr().out
    with Image.open(path) as image:
        assert image.n_frames == 4 and image.size == (640, 256)


@pytest.mark.parametrize(
    "frames, match",
    [
        (np.zeros((6, 16, 16, 3), np.uint8), r"\(T, C, H, W, 3\).*\(6, 16, 16, 3\)"),
        (np.zeros((6, 2, 16, 16, 4), np.uint8), r"got shape \(6, 2, 16, 16, 4\)"),
        (np.zeros((0, 2, 16, 16, 3), np.uint8), "T, C, H, W >= 1"),
        (np.zeros((6, 2, 16, 16, 3), np.float32), "must be uint8.*float32"),
    ],
    ids=["rank", "channels", "empty", "dtype"],
)
def test_write_video_bad_frames(tmp_path, frames, match):
    with pytest.raises(ValueError, match=match):
        write_video(frames, tmp_path / "bad.mp4")
    assert not (tmp_path / "bad.mp4").exists()


def test_write_video_bad_suffix(tmp_path):
    with pytest.raises(ValueError, match=r"\.mp4 or \.gif"):
        write_video(camera_frames(), tmp_path / "episode.avi")


def test_the_seeds_mean_leaves_out_a_held_seeds_missing_step_means():
    # training.hold_finished: a held seed has no steps, so its losses are NaN; its success is real.
    summary = seed_summary(
        {
            "train/critic_loss": np.array([np.nan, 2.0, 4.0]),
            "episode/success_rate": np.array([1.0, 0.5, 0.0]),
            "train/held": np.array([1.0, 0.0, 0.0]),
        }
    )
    assert summary["train/critic_loss"] == 3.0
    assert summary["episode/success_rate"] == 0.5
    assert summary["episode/success_rate/seed0"] == 1.0
    assert np.isnan(seed_summary({"x": np.array([np.nan, np.nan])})["x"])
