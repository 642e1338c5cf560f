"""Pictures for a FOCUS run, drawn with OpenCV on torch uint8 images (no matplotlib, no numpy import).

    line_plot     the learning curve (episode return vs env frames, optionally mean +- std over
                  seeds as a shaded band) and the world-model losses
    bar_plot      Fig. 7 analogue: the most frequently selected control units; Fig. 15 analogue:
                  the selection frequency of every unit, the top ones highlighted in red
    heatmap       Fig. 8 analogue: the preference policy's Bernoulli probabilities over time
                  (x = step, one row per control unit)
    prompt_panel  Fig. 13 analogue: an env frame with a panel on its right listing the control units,
                  red bars for those the prompt selects (one video frame)
    write_video   frames -> mp4

Every picture is a uint8 torch tensor [H, W, 3] in RGB order; with `path` it is also written as a
PNG. How the drawing works: an image is a torch tensor, `img.numpy()` is a numpy *view* of the
same memory, and cv2's drawing calls (line, rectangle, putText, ...) paint into that view in place.
cv2 stores files in BGR order, so colours are flipped only when writing (`_save`, `write_video`).
"""
import math
import os

import cv2
import torch

FONT = cv2.FONT_HERSHEY_SIMPLEX
WHITE, BLACK, GREY, LIGHT = (255, 255, 255), (30, 30, 30), (120, 120, 120), (225, 225, 225)
RED, BAR_BLUE = (214, 39, 40), (110, 140, 180)
# distinct line colours (RGB), one per series in order
PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
           (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]
# heatmap colour map: value 0 -> white, 1 -> dark red, linear in between these anchors
HEAT_ANCHORS = torch.tensor([[255, 255, 255], [252, 187, 161], [251, 106, 74], [203, 24, 29], [103, 0, 13]],
                            dtype=torch.float32)


# ----------------------------------------------------------------------------------------------
# Small helpers: numbers, text, saving
# ----------------------------------------------------------------------------------------------

def tick_labels(ticks):
    """Labels for a row of ticks, with one shared unit suffix (k, M, G) and just enough decimals
    to tell neighbours apart: [0, 5000, 10000] -> ['0', '5k', '10k'], [0.5, 1, 1.5] -> ['0.5', '1.0', '1.5']."""
    big = max(abs(t) for t in ticks)
    step = min([abs(b - a) for a, b in zip(ticks, ticks[1:])] or [big or 1.0])
    # a suffix only where it saves digits: 900..1100 in steps of 50 stays '900', '950', ...
    div, suffix = next(((d, s) for d, s in ((1e9, "G"), (1e6, "M"), (1e3, "k")) if big >= d and step >= d / 10),
                       (1.0, ""))
    for dec in range(7):                     # fewest decimals that still show every tick exactly
        if all(abs(round(t / div, dec) * div - t) <= 1e-3 * step for t in ticks):
            break
    return ["0" if t == 0 else f"{t / div:.{dec}f}{suffix}" for t in ticks]


def nice_ticks(lo, hi, n=5):
    """About n 'round' tick values (steps 1, 2, 2.5, 5 x 10^k) inside [lo, hi]."""
    raw = (hi - lo) / n
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw * 0.999)
    first = math.ceil(lo / step - 1e-9) * step
    count = int(math.floor((hi - first) / step + 1e-9)) + 1
    return [round(first + i * step, 10) for i in range(count)]


def _floats(values):
    """Tensor / list (None allowed) -> list of floats, None and inf becoming NaN."""
    if isinstance(values, torch.Tensor):
        values = values.detach().float().cpu().flatten().tolist()
    return [float(v) if v is not None and math.isfinite(float(v)) else math.nan for v in values]


def _text(img, s, x, y, scale=0.45, color=BLACK, align="left", valign="baseline", thick=1):
    """Anti-aliased text; align left/center/right around x, valign baseline/center/top around y."""
    (tw, th), _ = cv2.getTextSize(s, FONT, scale, thick)
    x -= {"left": 0, "center": tw // 2, "right": tw}[align]
    y += {"baseline": 0, "center": th // 2, "top": th}[valign]
    cv2.putText(img.numpy(), s, (int(x), int(y)), FONT, scale, color, thick, cv2.LINE_AA)


def _text_width(s, scale, thick=1):
    return cv2.getTextSize(s, FONT, scale, thick)[0][0]


def _vtext(img, s, cx, cy, scale=0.45, color=BLACK):
    """Text rotated 90 degrees (read bottom to top), centred on (cx, cy).

    cv2 cannot rotate text, so it is drawn on a small white patch that is rotated with torch and
    pasted with a pixel-wise minimum (dark text wins over the white background)."""
    (tw, th), base = cv2.getTextSize(s, FONT, scale, 1)
    patch = torch.full((th + base + 4, tw + 4, 3), 255, dtype=torch.uint8)
    _text(patch, s, 2, th + 2, scale, color)
    patch = torch.rot90(patch, 1, dims=(0, 1))               # counter-clockwise
    h, w = patch.shape[:2]
    y0, x0 = max(0, int(cy - h / 2)), max(0, int(cx - w / 2))
    region = img[y0:y0 + h, x0:x0 + w]
    region.copy_(torch.minimum(region, patch[:region.shape[0], :region.shape[1]]))


def _title(img, s, y=24):
    """Centred title, shrunk if it is wider than the image."""
    scale = min(0.6, 0.6 * (img.shape[1] - 16) / max(1, _text_width(s, 0.6)))
    _text(img, s, img.shape[1] // 2, y, scale, BLACK, align="center")


def _canvas(w, h):
    return torch.full((int(h), int(w), 3), 255, dtype=torch.uint8)


def _save(img, path):
    """Write an RGB image as PNG (cv2 wants BGR), creating the parent folders."""
    if path is not None:
        os.makedirs(os.path.dirname(os.path.abspath(str(path))), exist_ok=True)
        if not cv2.imwrite(str(path), img.flip(-1).contiguous().numpy()):
            raise RuntimeError(f"cv2.imwrite could not write {path}")
    return img


# ----------------------------------------------------------------------------------------------
# 1. Line plot (learning curve, losses)
# ----------------------------------------------------------------------------------------------

def _finite_pairs(*columns):
    """Zip columns of numbers, dropping every row that has a NaN / None / inf in it."""
    return [row for row in zip(*map(_floats, columns)) if not any(math.isnan(v) for v in row)]


def _legend(img, names, colour, y, x0, x1):
    """Legend entries side by side (wrapping to a new row when full); returns the y below it."""
    x = x0
    for n in names:
        entry_w = 28 + _text_width(n, 0.42) + 14
        if x > x0 and x + entry_w > x1:          # start a new row
            x, y = x0, y + 18
        cv2.line(img.numpy(), (x, y), (x + 22, y), colour[n], 2, cv2.LINE_AA)
        _text(img, n, x + 28, y, 0.42, BLACK, valign="center")
        x += entry_w
    return y + 14


def line_plot(series, title, xlabel, ylabel, path=None, size=(640, 400), bands=None):
    """series: {name: (xs, ys)}; bands: {name: (xs, lo, hi)} shaded in that series' colour.

    None / NaN points are skipped, a series with one point is drawn as a dot, and no data at all
    gives an empty frame that says 'no data yet'."""
    w, h = size
    img = _canvas(w, h)
    bands = bands or {}
    colour = {name: PALETTE[i % len(PALETTE)] for i, name in enumerate(series)}
    data = {name: _finite_pairs(xs, ys) for name, (xs, ys) in series.items()}
    spread = {name: _finite_pairs(*cols) for name, cols in bands.items()}
    pts = [p for ps in data.values() for p in ps] + [(x, v) for rows in spread.values() for x, a, b in rows
                                                      for v in (a, b)]
    _title(img, title)
    right, bottom = w - 22, h - 46
    top = _legend(img, list(series), colour, 44, 60, right) + 4 if series else 40
    if not pts:
        cv2.rectangle(img.numpy(), (60, top), (right, bottom), GREY, 1)
        _text(img, "no data yet", (60 + right) // 2, (top + bottom) // 2, 0.7, GREY, "center", "center")
        return _save(img, path)

    # axis ranges: x spans the data, y gets a 5 % margin; equal ends are widened so ticks exist
    x0, x1 = min(p[0] for p in pts), max(p[0] for p in pts)
    y0, y1 = min(p[1] for p in pts), max(p[1] for p in pts)
    if x1 - x0 < 1e-12:
        x0, x1 = x0 - max(1.0, abs(x0) * 0.1), x1 + max(1.0, abs(x1) * 0.1)
    pad = 0.05 * (y1 - y0) if y1 - y0 > 1e-12 else max(1.0, abs(y0) * 0.1)
    y0, y1 = y0 - pad, y1 + pad
    xt, yt = nice_ticks(x0, x1), nice_ticks(y0, y1)
    xl, yl = tick_labels(xt), tick_labels(yt)
    left = 34 + max(_text_width(s, 0.4) for s in yl)   # room for the y tick labels and the y label

    def px(x):                                         # data -> pixel coordinates
        return int(round(left + (x - x0) / (x1 - x0) * (right - left)))

    def py(y):
        return int(round(bottom - (y - y0) / (y1 - y0) * (bottom - top)))

    # grid, ticks and axis labels
    for t, s in zip(xt, xl):
        cv2.line(img.numpy(), (px(t), top), (px(t), bottom), LIGHT, 1)
        _text(img, s, px(t), bottom + 16, 0.4, GREY, "center")
    for t, s in zip(yt, yl):
        cv2.line(img.numpy(), (left, py(t)), (right, py(t)), LIGHT, 1)
        _text(img, s, left - 5, py(t), 0.4, GREY, "right", "center")
    cv2.rectangle(img.numpy(), (left, top), (right, bottom), GREY, 1)
    _text(img, xlabel, (left + right) // 2, h - 8, 0.45, BLACK, "center")
    _vtext(img, ylabel, 10, (top + bottom) // 2, 0.45)

    # shaded bands: a filled polygon (upper edge forward, lower edge back), blended 25 % over the plot
    for name, rows in spread.items():
        if len(rows) >= 2:
            poly = [(px(x), py(b)) for x, _, b in rows] + [(px(x), py(a)) for x, a, _ in reversed(rows)]
            overlay = img.clone()
            cv2.fillPoly(overlay.numpy(), [torch.tensor(poly, dtype=torch.int32).numpy()],
                         colour.get(name, GREY), cv2.LINE_AA)
            img.copy_((0.75 * img.float() + 0.25 * overlay.float()).round().to(torch.uint8))

    # the lines themselves (a series with a single point gets a dot so that it is visible)
    for name, ps in data.items():
        line = torch.tensor([(px(x), py(y)) for x, y in ps], dtype=torch.int32).reshape(-1, 1, 2)
        if len(ps) == 1:
            cv2.circle(img.numpy(), tuple(line[0, 0].tolist()), 4, colour[name], -1, cv2.LINE_AA)
        elif len(ps) > 1:
            cv2.polylines(img.numpy(), [line.numpy()], False, colour[name], 2, cv2.LINE_AA)
    return _save(img, path)


# ----------------------------------------------------------------------------------------------
# 2. Bar plot (Fig. 7 and Fig. 15 analogues)
# ----------------------------------------------------------------------------------------------

def bar_plot(labels, values, title, path=None, size=None, highlight=None, horizontal=True):
    """One bar per label; bars whose index is in `highlight` are red, the others grey-blue.

    The value axis runs from min(0, values) to max(1, values). Without `size`, the image grows by
    22 px per bar (height when horizontal, width when vertical) so that 38 labels stay readable."""
    vals = [0.0 if math.isnan(v) else v for v in _floats(values)]
    if len(vals) != len(labels):
        raise ValueError(f"{len(labels)} labels but {len(vals)} values")
    n, highlight = len(labels), set(highlight or ())
    lab_w = max([_text_width(s, 0.42) for s in labels] + [0])
    v0, v1 = min([0.0] + vals), max([1.0] + vals)
    ticks = nice_ticks(v0, v1)
    if horizontal:
        w, h = size or (640, 62 + 22 * max(n, 1))
        a0, a1 = 14 + lab_w, w - 44                      # value axis: pixel x of v0 and v1
        top, bottom = 36, h - 26
    else:
        w, h = size or (max(320, 70 + 22 * max(n, 1)), 300 + lab_w)
        a0, a1 = h - lab_w - 14, 64                      # value axis: pixel y of v0 and v1 (up)
        top, bottom = 50, w - 16                         # the bar axis runs left -> right here
    img = _canvas(w, h)
    _title(img, title)
    step = (bottom - top) / max(n, 1)                   # pixels per bar along the bar axis
    thick = max(2, int(step * 0.72))

    def pos(v):                                         # value -> pixel along the value axis
        return int(round(a0 + (v - v0) / (v1 - v0) * (a1 - a0)))

    for t, s in zip(ticks, tick_labels(ticks)):         # grid lines with tick labels
        if horizontal:
            cv2.line(img.numpy(), (pos(t), top - 4), (pos(t), bottom), LIGHT, 1)
            _text(img, s, pos(t), bottom + 16, 0.4, GREY, "center")
        else:
            cv2.line(img.numpy(), (top - 4, pos(t)), (bottom, pos(t)), LIGHT, 1)
            _text(img, s, top - 8, pos(t), 0.4, GREY, "right", "center")
    for i, (s, v) in enumerate(zip(labels, vals)):
        c = int(top + (i + 0.5) * step)                 # bar centre along the bar axis
        colour = RED if i in highlight else BAR_BLUE
        lo, hi = sorted((pos(0.0), pos(v)))
        if horizontal:
            cv2.rectangle(img.numpy(), (lo, c - thick // 2), (hi, c + thick // 2), colour, -1)
            _text(img, s, a0 - 6, c, 0.42, BLACK, "right", "center")
            _text(img, f"{v:.2f}", max(hi, pos(0.0)) + 4, c, 0.38, GREY, valign="center")
        else:
            cv2.rectangle(img.numpy(), (c - thick // 2, lo), (c + thick // 2, hi), colour, -1)
            _vtext(img, s, c, a0 + 8 + _text_width(s, 0.42) / 2, 0.42)
            _vtext(img, f"{v:.2f}", c, lo - 20, 0.36, GREY)
    if horizontal:
        cv2.line(img.numpy(), (pos(0.0), top - 4), (pos(0.0), bottom), GREY, 1)
    else:
        cv2.line(img.numpy(), (top - 4, pos(0.0)), (bottom, pos(0.0)), GREY, 1)
    return _save(img, path)


# ----------------------------------------------------------------------------------------------
# 3. Heatmap (Fig. 8 analogue)
# ----------------------------------------------------------------------------------------------

def colormap(values):
    """Values in [0, 1] (any shape) -> uint8 RGB (shape + [3]), interpolating HEAT_ANCHORS."""
    v = torch.nan_to_num(values.detach().float().cpu(), nan=0.0).clamp(0, 1) * (len(HEAT_ANCHORS) - 1)
    i = v.floor().long().clamp(max=len(HEAT_ANCHORS) - 2)
    frac = (v - i).unsqueeze(-1)
    return ((1 - frac) * HEAT_ANCHORS[i] + frac * HEAT_ANCHORS[i + 1]).round().to(torch.uint8)


def heatmap(matrix, row_labels, title, xlabel, path=None, cell=(6, 14)):
    """matrix [T, D] in [0, 1]: T time steps along x, one row per label (D of them)."""
    matrix = torch.as_tensor(matrix).detach().float().cpu().reshape(len(matrix), -1)
    T, D = matrix.shape
    if D != len(row_labels):
        raise ValueError(f"matrix has {D} columns but {len(row_labels)} row labels")
    cw, ch = cell
    scale = min(0.42, 0.8 * ch / cv2.getTextSize("Ag", FONT, 1.0, 1)[0][1])   # label font fits a row
    left = 12 + max([_text_width(s, scale) for s in row_labels] + [0])
    top, pw, ph = 40, T * cw, D * ch
    w = max(left + pw + 70, _text_width(title, 0.6) + 20)
    left += (w - (left + pw + 70)) // 2                  # centre a narrow map under a long title
    img = _canvas(w, top + ph + 50)
    _title(img, title)

    # the cells: [D, T] colours, each value blown up to a cw x ch block of pixels
    cells = colormap(matrix.T).repeat_interleave(ch, 0).repeat_interleave(cw, 1)
    img[top:top + ph, left:left + pw] = cells
    cv2.rectangle(img.numpy(), (left - 1, top - 1), (left + pw, top + ph), GREY, 1)
    for d, s in enumerate(row_labels):
        _text(img, s, left - 6, top + d * ch + ch // 2, scale, BLACK, "right", "center")
    for t in range(0, T, 20):                                # x ticks every 20 steps
        x = left + t * cw + cw // 2
        cv2.line(img.numpy(), (x, top + ph), (x, top + ph + 4), GREY, 1)
        _text(img, str(t), x, top + ph + 18, 0.4, GREY, "center")
    _text(img, xlabel, left + pw // 2, top + ph + 40, 0.45, BLACK, "center")

    # colour bar: 1 at the top, 0 at the bottom
    bx, bh = left + pw + 16, max(ph, 40)
    ramp = torch.linspace(1, 0, bh).unsqueeze(1).expand(bh, 14)
    img[top:top + bh, bx:bx + 14] = colormap(ramp)
    cv2.rectangle(img.numpy(), (bx - 1, top - 1), (bx + 14, top + bh), GREY, 1)
    _text(img, "1", bx + 19, top + 4, 0.4, GREY, valign="center")
    _text(img, "0", bx + 19, top + bh - 4, 0.4, GREY, valign="center")
    return _save(img, path)


# ----------------------------------------------------------------------------------------------
# 4. Prompt panel (Fig. 13 analogue) and video
# ----------------------------------------------------------------------------------------------

def prompt_panel(frame, labels, selected, height=None, min_row=10):
    """frame [H, W, 3] uint8 RGB + a panel on its right: one row per label with a bar whose length
    is the value; red when selected (value >= 0.5), light grey otherwise.

    The rows share the frame's height (font shrinks to fit). If that would make a row shorter than
    `min_row` pixels, the picture grows taller instead (frame at the top, white below)."""
    frame = torch.as_tensor(frame).to(torch.uint8).cpu()
    if height is not None:                         # nearest-neighbour upscale: repeat source pixels
        H, W = frame.shape[:2]
        width = max(1, round(W * height / H))
        frame = frame[torch.arange(height) * H // height][:, torch.arange(width) * W // width]
    vals = [0.0 if math.isnan(v) else min(max(v, 0.0), 1.0) for v in _floats(selected)]
    if len(vals) != len(labels):
        raise ValueError(f"{len(labels)} labels but {len(vals)} selection values")
    H, W = frame.shape[:2]
    header = 20
    row = max(min_row, (H - header - 4) / max(len(labels), 1))
    scale = min(0.45, 0.75 * row / cv2.getTextSize("Ag", FONT, 1.0, 1)[0][1])
    lab_w = max([_text_width(s, scale) for s in labels] + [0])
    bar_w = 70
    panel_w = max(8 + lab_w + 8 + bar_w + 8, _text_width("selected dims", 0.42) + 16)
    img = _canvas(W + panel_w, max(H, int(header + row * len(labels) + 4)))
    img[:H, :W] = frame
    _text(img, "selected dims", W + 8, 14, 0.42, BLACK)
    bx = W + 8 + lab_w + 8                         # x where the bars start
    for i, (s, v) in enumerate(zip(labels, vals)):
        yc = int(header + (i + 0.5) * row)
        half = max(1, int(row * 0.35))
        on = v >= 0.5
        _text(img, s, bx - 6, yc, scale, BLACK if on else GREY, "right", "center")
        cv2.rectangle(img.numpy(), (bx, yc - half), (bx + bar_w, yc + half), (242, 242, 242), -1)  # track
        if v > 0:
            cv2.rectangle(img.numpy(), (bx, yc - half), (bx + max(1, int(v * bar_w)), yc + half),
                          RED if on else (190, 190, 190), -1)
    return img


def write_video(frames, path, fps=30):
    """Frames (uint8 RGB tensors [H, W, 3], all the same size) -> mp4 (codec 'mp4v'). Returns path."""
    if not frames:
        raise ValueError("write_video needs at least one frame")
    shape = tuple(frames[0].shape)
    for i, f in enumerate(frames):
        if tuple(f.shape) != shape or len(shape) != 3 or shape[2] != 3:
            raise ValueError(f"frame {i} has shape {tuple(f.shape)}, expected {shape} with 3 channels")
    os.makedirs(os.path.dirname(os.path.abspath(str(path))), exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (shape[1], shape[0]))
    if not writer.isOpened():
        raise RuntimeError(f"cv2.VideoWriter could not open {path} "
                           "(unsupported file extension, or OpenCV built without FFMPEG?)")
    try:
        for f in frames:
            writer.write(torch.as_tensor(f).to(torch.uint8).cpu().flip(-1).contiguous().numpy())  # RGB->BGR
    finally:
        writer.release()
    return path
