"""The one forward renderer: textures + material + G-buffer -> predicted linear pixel values.

Image formation (docs/conventions.md, spec "Image formation this manifest promises"):

    value = exposure * M(p) * light_rgb * I / d^2 * (n.w_i)+ * V * f

with f = f_d + f_a for cross-polarized frames and f = s * f_d + f_a + f_s for parallel-polarized
frames (s the per-channel diffuse scale of the parallel filter setting). n is the shading normal
(the interpolated vertex normal perturbed by the tangent-space normal map). Fitting, evaluation,
synthetic captures and novel-view renders all call `render`.
"""

from __future__ import annotations

from dataclasses import dataclass

from jaxtyping import Bool, Float
from torch import Tensor

from polarface.geometry.gbuffer import GBuffer
from polarface.shading.brdf import Material, evaluate_brdf
from polarface.shading.light import point_light_irradiance
from polarface.shading.normal_map import apply_normal_map
from polarface.textures.sampling import mip_level, sample_bilinear, sample_trilinear
from polarface.textures.texture_set import TextureSet


@dataclass(frozen=True)
class Lighting:
    """The flash: linear RGB intensity (intensity * colour) and the parallel-filter diffuse scale."""

    light_rgb: Float[Tensor, "3"]  # linear RGB intensity of the flash
    diffuse_scale_parallel: Float[Tensor, "3"]


@dataclass(frozen=True)
class RenderOutput:
    value: Float[Tensor, "N 3"]  # predicted linear pixel value
    diffuse: Float[Tensor, "N 3"]  # f_d (already scaled by s on parallel frames)
    ambient: Float[Tensor, "N 3"]  # f_a
    specular: Float[Tensor, "N 1"]  # f_s (zero on cross frames)
    irradiance: Float[Tensor, "N 1"]  # exposure * M(p) * (n.w_i)+ / d^2 * V (per unit light_rgb)
    shading_normal: Float[Tensor, "N 3"]


def sample_textures(textures: TextureSet, gb: GBuffer, filtering: str) -> dict[str, Float[Tensor, "N _"]]:
    """Look every map up at the records' uv: `bilinear` (finest level) or `trilinear` (mip level l)."""
    if filtering == "bilinear":
        return {k: sample_bilinear(v, gb.uv) for k, v in textures.maps().items()}
    if filtering == "trilinear":
        out = {}
        for k, v in textures.maps().items():
            level = mip_level(gb.log2_footprint, int(max(v.shape[-2:])))
            out[k] = sample_trilinear(v, gb.uv, level)
        return out
    raise ValueError(f"filtering must be 'bilinear' or 'trilinear', not {filtering!r}")


def render(
    textures: TextureSet,
    gb: GBuffer,
    material: Material,
    lighting: Lighting,
    *,
    filtering: str = "trilinear",
    visibility: Bool[Tensor, " N"] | None = None,
) -> RenderOutput:
    """Predicted linear values for every record of `gb` (see the module docstring)."""
    return shade(sample_textures(textures, gb, filtering), gb, material, lighting, visibility=visibility)


def shade(
    tex: dict[str, Float[Tensor, "N _"]],
    gb: GBuffer,
    material: Material,
    lighting: Lighting,
    *,
    visibility: Bool[Tensor, " N"] | None = None,
) -> RenderOutput:
    """`render` from the maps' values already looked up at every record (`sample_textures`): the image
    formation per record. The Gauss-Newton solver differentiates it with respect to those values."""
    n = apply_normal_map(tex["normal"], gb.normal, gb.tangent, gb.tangent_sign)
    terms = evaluate_brdf(tex["diffuse_albedo"], tex["specular_gain"], tex["ambient"], n, gb.w_i, gb.w_o, material)
    terms = terms.observed(gb.parallel, lighting.diffuse_scale_parallel)
    irradiance = point_light_irradiance(gb.exposure_atten, (n * gb.w_i).sum(-1, keepdim=True), gb.light_dist)
    if visibility is not None:
        irradiance = irradiance * visibility.to(irradiance.dtype)[:, None]
    f = terms.total()
    value = lighting.light_rgb.to(f.dtype) * irradiance * f
    return RenderOutput(value, terms.diffuse, terms.ambient, terms.specular, irradiance, n)
