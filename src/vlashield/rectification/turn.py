"""A camera turned on its mount (a knocked wrist camera), found and turned back.

A camera whose pose change is a pure rotation R sees the scene through the homography K R K^-1. The
rotation (angles about the camera's x, y and z axes, radians) minimises the masked squared photometric
error to the reference: a coarse grid over the three angles at Gaussian blur sigma 4 px, then Adam from
the ``refine`` best grid points at sigma 4, 2 and 1 px, on images area-downsampled to at most
``work_size`` px. Turning back warps every image of the episode through R; pixels the turned view did not
see are filled (``fill``).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from scipy.ndimage import gaussian_filter

from vlashield.rectification.configuration_rectification import ViewConfig
from vlashield.rectification.references import References

__all__ = ["estimate_turn", "rotation_matrix", "turn_back", "warp_rotation"]


def rotation_matrix(angles: torch.Tensor) -> torch.Tensor:
    """(3,) angles about the camera's x, y, z axes (rad) -> (3, 3) R = Rz Ry Rx, differentiable."""
    (cx, cy, cz), (sx, sy, sz) = torch.cos(angles), torch.sin(angles)
    one, zero = torch.ones_like(cx), torch.zeros_like(cx)
    rx = torch.stack([one, zero, zero, zero, cx, -sx, zero, sx, cx]).reshape(3, 3)
    ry = torch.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy]).reshape(3, 3)
    rz = torch.stack([cz, -sz, zero, sz, cz, zero, zero, zero, one]).reshape(3, 3)
    return rz @ ry @ rx


def warp_rotation(
    image: torch.Tensor, angles: torch.Tensor, fovy_deg: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """``image`` (C, S, S) seen by the same camera turned by R(angles): output pixel with ray r samples
    the input where R r projects. Returns the warped (C, S, S) image and the (S, S) bool mask of output
    pixels that fall inside the input."""
    size = image.shape[-1]
    f = 1.0 / math.tan(math.radians(fovy_deg) / 2)  # focal length in normalised image units
    lin = (torch.arange(size, dtype=torch.float32) + 0.5) / size * 2 - 1
    yy, xx = torch.meshgrid(lin, lin, indexing="ij")
    rays = torch.stack([xx / f, yy / f, torch.ones_like(xx)], -1) @ rotation_matrix(angles).T
    src = rays[..., :2] / rays[..., 2:3] * f
    inside = (src.abs() <= 1).all(-1) & (rays[..., 2] > 0)
    return F.grid_sample(image[None], src[None], align_corners=False)[0], inside


def _gaussian(image: torch.Tensor, sigma: float) -> torch.Tensor:
    """(C, S, S) blurred by a Gaussian of ``sigma`` px (the coarse-to-fine levels of the estimate)."""
    return torch.from_numpy(gaussian_filter(image.numpy(), (0, sigma, sigma)))


def _chw(image: np.ndarray) -> torch.Tensor:
    """(S, S, 3) uint8 -> (3, S, S) float in grey levels 0-255."""
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float()


def estimate_turn(
    refs: References, cfg: ViewConfig, task: str, camera: str, image: np.ndarray
) -> tuple[np.ndarray, float]:
    """The angles (3,) rad that turn ``image`` ((S, S, 3) uint8, this camera's) back onto its
    reference, and the masked mean squared error left ((0-1 intensities)^2 summed over channels)."""
    ref_img, ref_mask = refs.get(task, camera)
    if image.shape != ref_img.shape:
        raise ValueError(f"{camera}: image {image.shape} does not match the reference's {ref_img.shape}")
    fovy = refs.fovy[camera]
    obs, ref, mask = _chw(image) / 255.0, _chw(ref_img) / 255.0, torch.from_numpy(ref_mask).float()
    if obs.shape[-1] > cfg.work_size:  # the angles do not depend on the resolution; the cost does
        obs, ref = (F.interpolate(x[None], size=cfg.work_size, mode="area")[0] for x in (obs, ref))
        mask = F.interpolate(mask[None, None], size=cfg.work_size, mode="area")[0, 0]  # pixel weights
    blurred = {s: (_gaussian(obs, s), _gaussian(ref, s)) for s in (4.0, 2.0, 1.0)}

    def loss(angles: torch.Tensor, sigma: float) -> torch.Tensor:
        o, r = blurred[sigma]
        warped, inside = warp_rotation(o, angles, fovy)
        weight = mask * inside
        return (((warped - r) ** 2).sum(0) * weight).sum() / weight.sum().clamp(min=1.0)

    span = np.radians(np.linspace(-cfg.grid_degrees, cfg.grid_degrees, 5))
    grid = [torch.tensor([a, b, c], dtype=torch.float32) for a in span for b in span for c in span]
    with torch.no_grad():
        scored = sorted(grid, key=lambda a: loss(a, 4.0).item())
    best: tuple[float, torch.Tensor] | None = None
    for start in scored[: cfg.refine]:
        angles = start.clone().requires_grad_(True)
        opt = torch.optim.Adam([angles], lr=0.02)
        for sigma in (4.0, 2.0, 1.0):
            for _ in range(cfg.iterations):
                opt.zero_grad()
                loss(angles, sigma).backward()
                opt.step()
        with torch.no_grad():
            final = loss(angles, 1.0).item()
        if best is None or final < best[0]:
            best = (final, angles.detach())
    assert best is not None  # at least one grid point was refined
    return best[1].numpy().astype(np.float64), best[0]


def turn_back(
    refs: References, task: str, camera: str, image: np.ndarray, angles: np.ndarray, fill: str
) -> np.ndarray:
    """``image`` warped back through the rotation ``angles`` (3,) rad, uncovered pixels ``fill``ed."""
    warped, inside = warp_rotation(
        _chw(image), torch.as_tensor(angles, dtype=torch.float32), refs.fovy[camera]
    )
    fixed = warped.round().clamp(0, 255).byte().permute(1, 2, 0).numpy()
    return np.where(inside.numpy()[..., None], fixed, refs.fill(task, camera, fill))
