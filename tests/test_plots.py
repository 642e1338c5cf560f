"""Tests for plots.py: shapes, files that read back, and colours where they should (not) be."""
import cv2
import pytest
import torch

import plots

NAMES = ["abdomen_y", "abdomen_z", "right_hip_x", "right_knee", "left_shoulder1", "left_elbow"]


def has_colour(img, rgb):
    """True if some pixel of img [H, W, 3] is exactly the RGB colour."""
    return bool((img == torch.tensor(rgb, dtype=torch.uint8)).all(-1).any())


def is_red(img):
    """Mask of clearly red pixels (r high, g and b low)."""
    r, g, b = img.int().unbind(-1)
    return (r > 150) & (g < 90) & (b < 90)


def check_image(img, h=None, w=None):
    assert isinstance(img, torch.Tensor) and img.dtype == torch.uint8 and img.ndim == 3 and img.shape[2] == 3
    if h is not None:
        assert tuple(img.shape[:2]) == (h, w)


# -------------------------------------------------------------------------------------------
# numbers
# -------------------------------------------------------------------------------------------

def test_tick_labels_are_compact_and_distinct():
    assert plots.tick_labels([0, 5000, 10000]) == ["0", "5k", "10k"]
    assert plots.tick_labels([0.0, 0.5, 1.0]) == ["0", "0.5", "1.0"]
    assert plots.tick_labels([1.5e6]) == ["1.5M"] and plots.tick_labels([0.25]) == ["0.25"]   # a lone number
    ticks = plots.nice_ticks(999.0, 1001.0)
    assert len(set(plots.tick_labels(ticks))) == len(ticks) >= 3


# -------------------------------------------------------------------------------------------
# line plot
# -------------------------------------------------------------------------------------------

def test_line_plot_size_png_and_colour(tmp_path):
    xs = [0, 5000, 10000, 15000]
    path = tmp_path / "sub" / "curve.png"
    img = plots.line_plot({"a": (xs, [0.0, 1.0, None, 3.0]), "b": (xs, [3.0, float("nan"), 1.0, 0.0])},
                          "return", "frames", "return", path, size=(500, 300),
                          bands={"a": (xs, [-1, 0, 1, 2], [1, 2, 3, 4])})
    check_image(img, 300, 500)
    back = cv2.imread(str(path))
    assert back is not None and back.shape == (300, 500, 3)
    # cv2 writes BGR: reading back and flipping channels gives the RGB image again
    assert torch.equal(torch.from_numpy(back).flip(-1), img)
    assert has_colour(img, plots.PALETTE[0]) and has_colour(img, plots.PALETTE[1])

    empty = plots.line_plot({}, "return", "frames", "return", size=(500, 300))
    check_image(empty, 300, 500)
    assert not torch.equal(img, empty)
    assert not has_colour(empty, plots.PALETTE[0])


def test_line_plot_single_point_and_all_nan():
    dot = plots.line_plot({"a": ([7], [2.0])}, "t", "x", "y")
    check_image(dot, 400, 640)
    assert has_colour(dot, plots.PALETTE[0])
    nothing = plots.line_plot({"a": ([1, 2], [None, float("nan")])}, "t", "x", "y")
    assert not has_colour(nothing[60:], plots.PALETTE[0])     # below the legend: no line drawn


# -------------------------------------------------------------------------------------------
# bar plot
# -------------------------------------------------------------------------------------------

def test_bar_plot_grows_and_highlights(tmp_path):
    small = plots.bar_plot(NAMES[:3], [0.1, 0.5, 0.9], "top", tmp_path / "bar.png")
    big = plots.bar_plot([f"unit_{i}" for i in range(38)], [i / 38 for i in range(38)], "all")
    check_image(small)
    check_image(big)
    assert big.shape[0] > small.shape[0] + 30 * 22
    assert cv2.imread(str(tmp_path / "bar.png")).shape == tuple(small.shape)
    assert not is_red(small).any()
    red = plots.bar_plot(NAMES[:3], [0.1, 0.5, 0.9], "top", highlight={1})
    assert is_red(red).sum() > 100
    sized = plots.bar_plot(NAMES, [0.2] * 6, "sized", size=(400, 250))
    check_image(sized, 250, 400)


def test_bar_plot_vertical_and_bad_lengths():
    img = plots.bar_plot(NAMES, [0.3, 0.6, 0.1, 1.0, 0.0, 0.5], "v", horizontal=False, highlight={3})
    check_image(img)
    assert is_red(img).any()
    with pytest.raises(ValueError):
        plots.bar_plot(NAMES, [0.5], "bad")


# -------------------------------------------------------------------------------------------
# heatmap
# -------------------------------------------------------------------------------------------

def test_heatmap_size_and_values(tmp_path):
    zeros = plots.heatmap(torch.zeros(100, 6), NAMES, "probs", "step", tmp_path / "h.png")
    ones = plots.heatmap(torch.ones(100, 6), NAMES, "probs", "step")
    check_image(zeros)
    assert zeros.shape == ones.shape and zeros.shape[1] >= 100 * 6 and zeros.shape[0] >= 6 * 14
    assert not torch.equal(zeros, ones)
    assert cv2.imread(str(tmp_path / "h.png")).shape == tuple(zeros.shape)
    dark = torch.tensor(plots.HEAT_ANCHORS[-1].tolist(), dtype=torch.uint8)
    n_dark = lambda img: int((img == dark).all(-1).sum())
    assert n_dark(ones) > 100 * 6 * 6 * 14 * 0.9 > n_dark(zeros)   # cells coloured, only colour bar in zeros
    with pytest.raises(ValueError):
        plots.heatmap(torch.zeros(10, 5), NAMES, "probs", "step")


def test_colormap_ends():
    c = plots.colormap(torch.tensor([0.0, 1.0, float("nan"), 2.0]))
    assert c[0].tolist() == [255, 255, 255] and c[1].tolist() == plots.HEAT_ANCHORS[-1].tolist()
    assert c[2].tolist() == c[0].tolist() and c[3].tolist() == c[1].tolist()


# -------------------------------------------------------------------------------------------
# prompt panel and video
# -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("n", [6, 21, 39])
def test_prompt_panel(n):
    frame = torch.full((64, 64, 3), 128, dtype=torch.uint8)   # grey: no red in the frame itself
    labels = [f"unit_{i}" for i in range(n)]
    off = plots.prompt_panel(frame, labels, [0.0] * n, height=256)
    check_image(off)
    assert off.shape[1] > 256 and off.shape[0] >= 256
    assert torch.equal(off[:256, :256], torch.full((256, 256, 3), 128, dtype=torch.uint8))
    assert not is_red(off).any()
    sel = torch.zeros(n)
    sel[n // 2] = 1.0
    on = plots.prompt_panel(frame, labels, sel, height=256)
    assert on.shape == off.shape and is_red(on[:, 256:]).any()
    plain = plots.prompt_panel(frame, labels, [0.3] * n)                 # no upscale, probabilities
    assert plain.shape[1] > 64 and not is_red(plain).any()


def test_write_video(tmp_path):
    frames = [torch.full((48, 64, 3), 20 * i, dtype=torch.uint8) for i in range(10)]
    path = plots.write_video(frames, tmp_path / "videos" / "eval.mp4", fps=10)
    assert (tmp_path / "videos" / "eval.mp4").stat().st_size > 0
    cap = cv2.VideoCapture(str(path))
    count = 0
    while True:
        ok, f = cap.read()
        if not ok:
            break
        assert f.shape == (48, 64, 3)
        count += 1
    cap.release()
    assert count == 10


def test_write_video_rejects_bad_frames(tmp_path):
    with pytest.raises(ValueError):
        plots.write_video([torch.zeros(48, 64, 3, dtype=torch.uint8), torch.zeros(48, 60, 3, dtype=torch.uint8)],
                          tmp_path / "bad.mp4")
    with pytest.raises(ValueError):
        plots.write_video([], tmp_path / "empty.mp4")


def test_write_video_unopenable_writer_raises(tmp_path):
    with pytest.raises(RuntimeError, match="VideoWriter"):
        plots.write_video([torch.zeros(8, 8, 3, dtype=torch.uint8)], tmp_path / "clip.no_such_container")
