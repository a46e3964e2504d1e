"""Draws docs/pipeline.png, the model's pipeline (README and docs): `python docs/src/pipeline_figure.py`.

Pillow only, with DejaVu Sans where it is installed (Debian: fonts-dejavu-core).
"""

from pathlib import Path

from PIL import Image, ImageDraw, ImageFont

W, H = 1200, 400
BOX_W, BOX_H, GAP = 206, 92, 30
TRAIN = [
    "example poses\nF × V × 3,\nK control vertices",
    "abstract bones,\nskinning weights\n(§6.1)",
    "bone rotations from\nnearby controls:\nkernel CCA (§6.1.1)",
    "edge stretch (ours),\nPoisson solve\nfactorised (§6.1.3)",
    "displacement models\nper detailed vertex\n(§5, §6.2; optional)",
]
SYNTH = [
    "control positions\nK × 3 (keys,\ncapture, IK)",
    "blended bone\nrotations\n(Eq. 3)",
    "bone translations:\none sparse solve",
    "skinned mesh\n(LBS, Eq. 1)",
    "+ displacements along\nthe normals (Eq. 4):\ndetailed mesh",
]


def main() -> None:
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    font, title = _font(16), _font(19)
    x0 = (W - (5 * BOX_W + 4 * GAP)) // 2
    rows = [(60, TRAIN, "training, once per model", (222, 235, 247)),
            (290, SYNTH, "synthesis, every frame", (229, 245, 224))]
    for y, labels, name, fill in rows:
        d.text((x0, y - 34), name, fill="black", font=title)
        for i, text in enumerate(labels):
            x = x0 + i * (BOX_W + GAP)
            d.rounded_rectangle([x, y, x + BOX_W, y + BOX_H], radius=10, fill=fill, outline=(60, 60, 60), width=2)
            d.multiline_text((x + BOX_W / 2, y + BOX_H / 2), text, fill="black", font=font, anchor="mm",
                             align="center", spacing=4)
            if i:
                _arrow(d, (x - GAP + 2, y + BOX_H / 2), (x - 3, y + BOX_H / 2))
    d.text((W / 2, 60 + BOX_H + 48), "the model file keeps what every synthesis stage needs: bones, weights, regressors, "
           "the factorised solve, the detail models", fill=(70, 70, 70), font=font, anchor="mm")
    out = Path(__file__).resolve().parents[1] / "pipeline.png"
    img.save(out, optimize=True)
    print(out)


def _font(size: int):
    try:
        return ImageFont.truetype("DejaVuSans.ttf", size)
    except OSError:
        return ImageFont.load_default(size=size)


def _arrow(d: ImageDraw.ImageDraw, a, b) -> None:
    """A horizontal arrow from a to b, pointing right."""
    (xb, yb) = b
    d.line([a, b], fill=(30, 30, 30), width=3)
    d.polygon([(xb - 10, yb - 6), (xb - 10, yb + 6), (xb, yb)], fill=(30, 30, 30))


if __name__ == "__main__":
    main()
