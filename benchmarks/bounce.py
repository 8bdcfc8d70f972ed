r"""One bounce of diffuse interreflection for the mismatch worlds (issue 10: "one bounce of
interreflection"), by Monte Carlo ray tracing against the mesh.

The paper's model, and every world's direct term, lights a surface point x by the flash alone. On a face
the flash also lights the cheek that the side of the nose sees, the eyelid that the eye socket sees, and
that light reaches x once more. One bounce of it:

    L_ind(x → ω_o) = ∫_Ω f_d(x, ω, ω_o) L_1(y(x, ω) → x) (n·ω) dω,
    L_1(y → x)    = f_d(y, ω_l(y), ω_yx) · exposure · M · (n_y·ω_l(y))₊ / d_l(y)² · V(y, light),

y the first surface point along ω, f_d the world's diffuse, V the flash's visibility from y (a shadow
ray). The integral is estimated with `samples` directions a point, cosine-distributed about the shading
normal (stratified in cos²θ), so that ∫ g (n·ω) dω ≈ π/K Σ g. Approximations, stated: the flash map M at
y is taken as M at x (the flash's angular map varies over an image, not over the few centimetres a bounce
spans); y is shaded with its interpolated mesh normal and its albedo (no normal map, no specular and no
ambient at y); rays that leave the mesh bring nothing (a black room); a back face hit brings nothing.
The light of a bounce is depolarized by the diffuse reflection at x, so through either filter it enters
as the diffuse term does (the world multiplies the parallel frames' by the diffuse scale s).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from polarface.geometry.gbuffer import MeshTensors, corner_weights, interpolate
from polarface.geometry.mesh import Mesh
from polarface.geometry.raycast import EmbreeCaster
from polarface.textures.sampling import sample_bilinear
from polarface.vectors import unit

RAY_OFFSET = 1e-4  # scaled-world units the rays start off the surface (the scenes' meshes are ~1 across)


class OneBounce:
    """Holds the mesh (scaled world, as the records' positions) and its BVH; `radiance` is the estimator."""

    def __init__(self, mesh: Mesh, samples: int = 32, seed: int = 0) -> None:
        self.mesh_t = MeshTensors.from_mesh(mesh, "cpu", torch.float64)
        self.caster = EmbreeCaster(mesh.positions, mesh.faces)
        self.samples = int(samples)
        self.seed = int(seed)
        self.calls = 0  # a different stream of directions for every chunk rendered

    def radiance(self, albedo: torch.Tensor, k_x: torch.Tensor, x: torch.Tensor, n_geom: torch.Tensor,
                 n: torch.Tensor, w_o: torch.Tensor, light_position: torch.Tensor, exposure_atten: torch.Tensor,
                 diffuse) -> torch.Tensor:
        """(N,3) one-bounce radiance toward ω_o per unit light RGB, before the polarizers. `albedo` (3,R,R)
        the diffuse albedo map (looked up at the points y), `k_x` (N,3) the albedo at x; x, n_geom (the
        interpolated mesh normal), n (the shading normal), w_o, light_position (N,3); exposure_atten (N,1):
        exposure · M at x; diffuse(k_d, cos_i, cos_o) the world's f_d."""
        gen = torch.Generator().manual_seed(self.seed * 1_000_003 + self.calls)
        self.calls += 1
        dt = torch.float64
        x, n_geom, n, w_o = (a.detach().to("cpu", dt) for a in (x, n_geom, n, w_o))
        light_position = light_position.detach().to("cpu", dt)
        e_x = exposure_atten.detach().to("cpu", dt)
        k_x = k_x.detach().to("cpu", dt)
        t1, t2 = _basis(n)
        co = (n * w_o).sum(-1, keepdim=True)
        total = torch.zeros(len(x), 3, dtype=dt)
        K = self.samples
        for k in range(K):
            u1 = (k + torch.rand(len(x), 1, generator=gen, dtype=dt)) / K  # sin²θ, stratified
            phi = 2 * math.pi * torch.rand(len(x), 1, generator=gen, dtype=dt)
            s, c = torch.sqrt(u1), torch.sqrt(1 - u1)
            d = s * torch.cos(phi) * t1 + s * torch.sin(phi) * t2 + c * n
            ok = ((d * n_geom).sum(-1) > 0) & (co[:, 0] > 0)  # not into the surface; x seen from its front
            idx = torch.nonzero(ok, as_tuple=True)[0]
            if len(idx) == 0:
                continue
            origin = x[idx] + RAY_OFFSET * n_geom[idx]
            hits = self.caster.intersect(origin.numpy(), d[idx].numpy())
            hit = torch.as_tensor(hits.hit)
            idx, dh = idx[hit], d[idx][hit]
            if len(idx) == 0:
                continue
            f = self.mesh_t.faces[torch.as_tensor(hits.tri[hits.hit])]
            w = corner_weights(torch.as_tensor(hits.b1[hits.hit]), torch.as_tensor(hits.b2[hits.hit]))
            m = self.mesh_t
            y, n_y, uv_y = (interpolate(a, f, w) for a in (m.positions, m.normals, m.uvs))
            n_y = unit(n_y)
            cos_o_y = -(n_y * dh).sum(-1, keepdim=True)  # toward x
            to_l = light_position[idx] - y
            d_l = to_l.norm(dim=-1, keepdim=True)
            w_l = to_l / d_l.clamp_min(1e-20)
            cos_i_y = (n_y * w_l).sum(-1, keepdim=True)
            lit = (cos_o_y[:, 0] > 0) & (cos_i_y[:, 0] > 0)
            if bool(lit.any()):
                sel = torch.nonzero(lit, as_tuple=True)[0]
                occ = self.caster.occluded((y[sel] + RAY_OFFSET * n_y[sel]).numpy(), w_l[sel].numpy(),
                                           np.maximum((d_l[sel, 0] - 2 * RAY_OFFSET).numpy(), 0.0))
                lit[sel[torch.as_tensor(occ)]] = False
            if not bool(lit.any()):
                continue
            idx, dh, y_sel = idx[lit], dh[lit], torch.nonzero(lit, as_tuple=True)[0]
            k_y = sample_bilinear(albedo.detach().to("cpu", dt), uv_y[y_sel])
            l1 = diffuse(k_y, cos_i_y[y_sel], cos_o_y[y_sel]) * e_x[idx] * cos_i_y[y_sel] / d_l[y_sel].square()
            ci_x = (n[idx] * dh).sum(-1, keepdim=True)
            total.index_add_(0, idx, diffuse(k_x[idx], ci_x, co[idx]) * l1)
        return total * (math.pi / K)


def _basis(n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Two unit tangents completing n (N,3) to an orthonormal frame (Frisvad / Duff et al.)."""
    sign = torch.where(n[:, 2:3] >= 0, 1.0, -1.0).to(n.dtype)
    a = -1.0 / (sign + n[:, 2:3])
    b = n[:, 0:1] * n[:, 1:2] * a
    t1 = torch.cat([1.0 + sign * n[:, 0:1] ** 2 * a, sign * b, -sign * n[:, 0:1]], -1)
    t2 = torch.cat([b, sign + n[:, 1:2] ** 2 * a, -n[:, 1:2]], -1)
    return t1, t2

