"""Variants of the TotalSegmentator example for the import-gate data tests (written to tmp_path).

Each returns the path of a new label map (int16 NIfTI) made from ``example_seg_v1_full.nii.gz``
of ``$PSP_EXAMPLE_DATA/totalsegmentator_example`` (3 mm RAS): cropped to a box around some
levels first, so a test resamples a few million voxels, not the whole abdomen.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy import ndimage

V1 = {"L1": 22, "L2": 21, "L3": 20, "L4": 19, "L5": 18}
BONES = (18, 19, 20, 21, 22, 23, 92)  # lumbar, T12, sacrum: resampled by their indicators


def source(data: Path) -> tuple[np.ndarray, np.ndarray]:
    """(int16[I, J, K] labels, 4x4 affine) of the example's v1 label map."""
    import nibabel as nib

    img = nib.load(data / "totalsegmentator_example" / "example_seg_v1_full.nii.gz")
    return np.asarray(img.dataobj).astype(np.int16), img.affine


def crop_levels(lab: np.ndarray, aff: np.ndarray, levels: list[str], margin_vox: int = 8):
    """The labels and affine cut to the levels' box plus ``margin_vox`` voxels (all x and y kept)."""
    z = np.nonzero(np.isin(lab, [V1[lv] for lv in levels]).any((0, 1)))[0]
    k0, k1 = max(z.min() - margin_vox, 0), min(z.max() + margin_vox + 1, lab.shape[2])
    a = aff.copy()
    a[:3, 3] = aff[:3, :3] @ np.array([0, 0, k0]) + aff[:3, 3]
    return lab[:, :, k0:k1], a


def resample_labels(lab: np.ndarray, aff: np.ndarray, vox_mm: tuple[float, float, float]):
    """Labels on voxels of ``vox_mm`` (same axes, same box): bones by trilinear interpolation of
    their indicators (>= 0.5, the larger wins), every other label nearest; the matching affine."""
    vox = np.sqrt((aff[:3, :3] ** 2).sum(0))
    zoom = np.asarray(vox_mm) / vox  # source voxels per new voxel
    shape = np.floor(np.array(lab.shape) / zoom).astype(int)
    coords = np.meshgrid(*[np.arange(n) * z + (z - 1) / 2 for n, z in zip(shape, zoom, strict=True)],
                         indexing="ij")
    out = ndimage.map_coordinates(lab, coords, order=0, mode="nearest").astype(np.int16)
    out[np.isin(out, BONES)] = 0
    best = np.zeros(shape, np.float32)
    for v in BONES:
        m = ndimage.map_coordinates((lab == v).astype(np.float32), coords, order=1, mode="nearest")
        take = (m >= 0.5) & (m > best)
        out[take], best = v, np.maximum(best, m)
    a = aff.copy()
    a[:3, :3] = aff[:3, :3] * zoom
    a[:3, 3] = aff[:3, :3] @ ((zoom - 1) / 2) + aff[:3, 3]
    return out, a


def reorient(lab: np.ndarray, aff: np.ndarray, perm: tuple[int, int, int], flips: tuple[int, ...]):
    """Voxel axes permuted (new axis a = old axis perm[a]) then flipped, with the matching affine:
    the same anatomy in another voxel order."""
    out = np.transpose(lab, perm)
    a = aff[:, [*perm, 3]].copy()
    for ax in flips:
        out = np.flip(out, ax)
        a[:3, 3] += a[:3, ax] * (out.shape[ax] - 1)
        a[:3, ax] = -a[:3, ax]
    return np.ascontiguousarray(out), a


def strip(lab: np.ndarray) -> np.ndarray:
    """Bone labels only: no muscle, organs or vessels (a vertebra-mask data set)."""
    return np.where(np.isin(lab, BONES), lab, 0).astype(np.int16)


def save(lab: np.ndarray, aff: np.ndarray, path: Path) -> Path:
    import nibabel as nib

    nib.save(nib.Nifti1Image(lab.astype(np.int16), aff), str(path))
    return path
