"""ColorChecker Classic reference values and colour differences (CIE ΔE2000), from colour-science.

Reference: X-Rite's published values for the ColorChecker Classic made after November 2014
(colour-science ``CCS_COLOURCHECKERS["ColorChecker24 - After November 2014"]``, CIE xyY under D50),
chromatically adapted to D65 (Bradford) and converted to linear sRGB / Rec. 709 primaries. The
assumption: the phone flash is close to D65 (white LEDs are ~5500-6500 K); the affine fit absorbs
the rest of the flash's colour together with the camera's response.

Patch order: row by row from "dark skin" (top left, chart upright, the brown patch first) to "black".
"""

from __future__ import annotations

import warnings
from functools import lru_cache

import numpy as np

from polarface.errors import require_optional

CHART = "ColorChecker24 - After November 2014"
ROWS, COLS = 4, 6
NEUTRALS = slice(18, 24)  # white 9.5 ... black 2
SCALE_PATCHES = (19, 20, 21, 22)  # neutral 8, 6.5, 5, 3.5: the exposure reference (white may clip)


def colour_science():
    """The colour-science package (module colour), or the one-line error naming the calibrate extra."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return require_optional("colour", "calibrate", "polarface calibrate color", package="colour-science")


@lru_cache(maxsize=1)
def reference_linear_rgb() -> np.ndarray:
    """(24, 3) float64 linear sRGB (D65) reflectances of the chart's patches."""
    colour = colour_science()
    cc = colour.CCS_COLOURCHECKERS[CHART]
    xyy = np.array(list(cc.data.values()), dtype=np.float64)
    xyz = colour.xyY_to_XYZ(xyy)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rgb = colour.XYZ_to_RGB(xyz, "sRGB", illuminant=cc.illuminant, chromatic_adaptation_transform="Bradford",
                                apply_cctf_encoding=False)
    rgb.setflags(write=False)
    return rgb


def patch_names() -> list[str]:
    return list(colour_science().CCS_COLOURCHECKERS[CHART].data.keys())


def delta_e2000(rgb: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """CIE ΔE2000 between linear sRGB (D65) colours, both on the reference's scale (white = its Y)."""
    colour = colour_science()
    d65 = colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"]

    def lab(x):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            xyz = colour.RGB_to_XYZ(np.asarray(x, np.float64), "sRGB", apply_cctf_decoding=False)
        return colour.XYZ_to_Lab(xyz, d65)

    return np.asarray(colour.delta_E(lab(rgb), lab(reference), method="CIE 2000"), dtype=np.float64)
