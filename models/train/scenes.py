"""Seeded synthetic road scenes for training and testing the project's small detectors.

An image is a road (grey gradient, lane marks, noise) under a sky, with vehicles (boxes with
windows and wheels) and pedestrians (a body and a head). One object kind is held out of training
as out-of-distribution: aircraft (a fuselage with wings and a tail), which the networks never see
while training; test scenes may hold them. Everything comes from a numpy Generator, so a seed
gives the same scene on every machine.

`scene(rng, width, height, kinds)` returns (image float32 [3, H, W] in 0..1, occupancy mask
float32 [H, W] of the in-distribution objects, boxes [(kind, x1, y1, x2, y2)] of every object).
"""

import numpy as np

KINDS_IN = ("vehicle", "pedestrian")
KIND_OOD = "aircraft"


def _background(rng, w, h):
    img = np.empty((3, h, w), np.float32)
    horizon = int(h * rng.uniform(0.3, 0.45))
    sky = np.array(rng.uniform([0.45, 0.55, 0.7], [0.7, 0.8, 0.95]), np.float32)
    road = np.float32(rng.uniform(0.25, 0.45))
    rows = np.arange(h, dtype=np.float32)[:, None]
    for c in range(3):
        img[c, :horizon] = sky[c] - 0.15 * rows[:horizon] / max(horizon, 1)
        img[c, horizon:] = road + 0.1 * (rows[horizon:] - horizon) / max(h - horizon, 1)
    # Lane marks.
    for lane_x in rng.uniform(0.2, 0.8, size=rng.integers(1, 3)):
        for y in range(horizon + 4, h, 12):
            x = int(lane_x * w + (y - horizon) * rng.uniform(-0.05, 0.05))
            img[:, y:y + 5, max(x - 1, 0):x + 2] = 0.85
    img += rng.normal(0, 0.03, img.shape).astype(np.float32)
    return img, horizon


def _vehicle(img, mask, rng, x, y, s):
    w, h = int(60 * s), int(30 * s)
    colour = rng.uniform(0.05, 0.95, 3)
    x1, y1 = x - w // 2, y - h
    sl = np.s_[max(y1, 0):max(y, 0), max(x1, 0):max(x1 + w, 0)]
    for c in range(3):
        img[c][sl] = colour[c]
    # Windows and wheels.
    wy = np.s_[max(y1 + h // 6, 0):max(y1 + h // 2, 0), max(x1 + w // 6, 0):max(x1 + 5 * w // 6, 0)]
    img[:, wy[0], wy[1]] = 0.15
    for wx in (x1 + w // 5, x1 + 4 * w // 5):
        r = max(int(6 * s), 2)
        img[:, max(y - r, 0):max(y + r // 2, 0), max(wx - r, 0):max(wx + r, 0)] = 0.05
    mask[sl] = 1.0
    return (x1, y1, x1 + w, y + max(int(3 * s), 1))


def _pedestrian(img, mask, rng, x, y, s):
    h, w = int(44 * s), int(14 * s)
    colour = rng.uniform(0.05, 0.9, 3)
    yy, xx = np.mgrid[0:img.shape[1], 0:img.shape[2]]
    body = ((xx - x) / max(w / 2, 1)) ** 2 + ((yy - (y - 0.4 * h)) / max(0.4 * h, 1)) ** 2 <= 1
    head = (xx - x) ** 2 + (yy - (y - 0.88 * h)) ** 2 <= max(0.12 * h, 1) ** 2
    for c in range(3):
        img[c][body] = colour[c]
        img[c][head] = 0.8 * colour[c] + 0.1
    mask[body | head] = 1.0
    return (x - w // 2, y - h, x + w // 2, y)


def _aircraft(img, mask_unused, rng, x, y, s):
    # Out of distribution: never in a training mask.
    L, T = int(90 * s), int(10 * s)
    shade = rng.uniform(0.75, 0.95)
    x1 = x - L // 2
    img[:, max(y - T, 0):max(y, 0), max(x1, 0):max(x1 + L, 0)] = shade
    wing = int(70 * s)
    img[:, max(y - T // 2 - 2, 0):max(y - T // 2 + 3, 0), max(x - wing // 2, 0):max(x + wing // 2, 0)] = shade - 0.1
    img[:, max(y - 3 * T, 0):max(y - T, 0), max(x1, 0):max(x1 + T, 0)] = shade - 0.05
    return (x1, y - 3 * T, x1 + L, y)


DRAW = {"vehicle": _vehicle, "pedestrian": _pedestrian, "aircraft": _aircraft}


def scene(rng, width=320, height=240, kinds=KINDS_IN, objects=(2, 6)):
    img, horizon = _background(rng, width, height)
    mask = np.zeros((height, width), np.float32)
    boxes = []
    n = int(rng.integers(objects[0], objects[1] + 1))
    # Far objects first so near ones occlude them.
    placed = sorted(
        (float(rng.uniform(horizon + 10, height)), kinds[int(rng.integers(len(kinds)))])
        for _ in range(n)
    )
    for y, kind in placed:
        s = 0.4 + 1.1 * (y - horizon) / max(height - horizon, 1)
        x = int(rng.uniform(0.05, 0.95) * width)
        scratch = np.zeros_like(mask)
        box = DRAW[kind](img, scratch, rng, x, int(y), s * width / 320)
        mask = np.maximum(mask * (scratch == 0), scratch)
        boxes.append((kind, *box))
    return np.clip(img, 0, 1), mask, boxes
