"""Writes the golden JPEGs `tests/golden.rs` compares `stageact_jpeg::encode_rgba` with.

Each frame is a synthetic test card (smooth gradients, hard-edged boxes, fine stripes: the
content of a rendered scene and worse), computed with integer arithmetic by the same formula as
the Rust test, and encoded by Pillow's libjpeg-turbo at quality 95 with Pillow's defaults
(4:2:0, standard tables, no optimised Huffman coding) — the settings of OpenCV's `imencode`,
which the G1's image server uses. Run from the repository root with Pillow installed:

    python3 jpeg/tests/golden/make.py
"""

import io
import pathlib

from PIL import Image, features


def card(w: int, h: int) -> bytes:
    px = bytearray()
    for y in range(h):
        for x in range(w):
            r = (x * 255) // max(w - 1, 1)
            g = (y * 255) // max(h - 1, 1)
            b = 96
            if (x // 40 + y // 30) % 3 == 0:  # boxes
                r, g, b = 200, 60 + (x % 7) * 10, 40
            if 100 <= y < 140 and x % 4 < 2:  # stripes
                r, g, b = 250, 250, 250
            px += bytes((r, g, b))
    return bytes(px)


def main() -> None:
    assert features.check_feature("libjpeg_turbo"), "Pillow must be built with libjpeg-turbo"
    here = pathlib.Path(__file__).parent
    for w, h in ((320, 240), (50, 38)):
        img = Image.frombytes("RGB", (w, h), card(w, h))
        buf = io.BytesIO()
        img.save(buf, "JPEG", quality=95)
        (here / f"card_{w}x{h}_q95.jpg").write_bytes(buf.getvalue())
        print(f"card_{w}x{h}_q95.jpg: {len(buf.getvalue())} bytes (libjpeg-turbo via Pillow {Image.__version__})")


if __name__ == "__main__":
    main()
