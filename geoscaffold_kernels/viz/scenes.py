"""A drawn tabletop scene standing in for a camera image when the user gives none (demo, viz)."""

from __future__ import annotations

from PIL import Image, ImageDraw


def synthetic_scene(view: int = 0, *, size: int = 224, seed: int = 0) -> Image.Image:
    """A simple tabletop picture (wall, table, three objects, a gripper) standing in for a camera image when
    no image is given, so kept-token overlays are readable. ``view`` moves the camera: 0 = front, 1 = left
    wrist-like close-up, 2 = right; ``seed`` moves the objects."""
    import random

    rnd = random.Random(seed * 1009 + view)
    img = Image.new("RGB", (size, size))
    d = ImageDraw.Draw(img)
    s = size / 224
    for y in range(size):  # wall: soft vertical gradient
        t = y / size
        d.line([(0, y), (size, y)], fill=(int(200 - 40 * t), int(210 - 40 * t), int(225 - 30 * t)))
    horizon = int((95 + 25 * (view % 3)) * s)
    shift = [0, -30, 30][view % 3] * s
    d.polygon(
        [
            (-40 * s + shift, size),
            (size + 40 * s + shift, size),
            (size * 0.85 + shift, horizon),
            (size * 0.15 + shift, horizon),
        ],
        fill=(150, 105, 70),
    )
    for k in range(6):  # wood grain
        f = (k + 1) / 7
        y = horizon + (size - horizon) * f
        xl = size * 0.15 + shift + (-40 * s - size * 0.15) * f
        xr = size * 0.85 + shift + (size + 40 * s - size * 0.85) * f
        d.line([(xl, y), (xr, y)], fill=(135, 92, 60), width=1)
    zoom = 1.6 if view % 3 == 1 else 1.0
    objs = [((214, 48, 49), "box"), ((9, 132, 227), "ellipse"), ((0, 184, 148), "ellipse")]
    for i, (col, shape) in enumerate(objs):
        cx = size * (0.25 + 0.25 * i) + rnd.uniform(-18, 18) * s + shift * 0.5
        cy = horizon + (size - horizon) * rnd.uniform(0.3, 0.7)
        r = (14 + 6 * i) * s * zoom * rnd.uniform(0.85, 1.15)
        box = [cx - r, cy - r, cx + r, cy + r]
        d.ellipse([cx - r, cy + r * 0.7, cx + r, cy + r * 1.2], fill=(110, 75, 50))  # shadow
        if shape == "box":
            d.rectangle(box, fill=col, outline=(90, 20, 20), width=max(1, int(2 * s)))
            d.polygon(
                [
                    (box[0], box[1]),
                    (box[0] + r * 0.5, box[1] - r * 0.5),
                    (box[2] + r * 0.5, box[1] - r * 0.5),
                    (box[2], box[1]),
                ],
                fill=tuple(min(255, c + 40) for c in col),
            )
        else:
            d.ellipse(box, fill=col, outline=tuple(c // 2 for c in col), width=max(1, int(2 * s)))
            d.ellipse([cx - r * 0.5, cy - r * 0.6, cx - r * 0.1, cy - r * 0.2], fill=(255, 255, 255))
    gx = size * (0.55 if view % 3 != 2 else 0.4)  # gripper from the top
    d.rectangle([gx - 8 * s, 0, gx + 8 * s, horizon * 0.55], fill=(90, 90, 100))
    d.rectangle([gx - 26 * s, horizon * 0.55, gx + 26 * s, horizon * 0.55 + 10 * s], fill=(70, 70, 80))
    for sgn in (-1, 1):
        x = gx + sgn * 20 * s
        d.rectangle(
            [x - 5 * s, horizon * 0.55 + 10 * s, x + 5 * s, horizon * 0.55 + 40 * s], fill=(60, 60, 70)
        )
    return img
