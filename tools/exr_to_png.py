"""Convert a linear EXR to an 8-bit sRGB PNG (clamped), e.g. for `make demo`.

    .venv/bin/python tools/exr_to_png.py IN.exr OUT.png
"""
import sys

import numpy as np
import OpenImageIO as oiio


def srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def main(argv) -> int:
    if len(argv) != 2:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    src, dst = argv
    buf = oiio.ImageBuf(src)
    if buf.has_error:
        print(f"exr_to_png: cannot read {src}: {buf.geterror()}", file=sys.stderr)
        return 1
    pix = buf.get_pixels(oiio.FLOAT)
    rgb = srgb(pix[..., :3])
    out = oiio.ImageBuf(oiio.ImageSpec(rgb.shape[1], rgb.shape[0], 3, oiio.UINT8))
    out.set_pixels(oiio.ROI(0, rgb.shape[1], 0, rgb.shape[0]), (rgb * 255 + 0.5).astype(np.uint8))
    if not out.write(dst):
        print(f"exr_to_png: cannot write {dst}: {out.geterror()}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
