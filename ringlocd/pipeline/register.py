"""Stage 6, register: point-to-plane ICP with a Tukey loss against the ring template (paper 2.3.2).

The template is the 24/10/3 mm CAD ring, sampled every ``TEMPLATE_STEP_MM``, together with the skin
seen through the hole (a disc at the entry point). It is the ICP *target*, so the point-to-plane
residuals use its exact CAD normals rather than normals estimated from noisy depth. The ROI cloud is
the source; ICP starts from the fitted pose.

Why k = 2.5 mm for the Tukey loss: depth may arrive in whole millimetres (takes of other sources;
the OAK's is 1/8 mm) and, on a ring facing the camera, most top-face pixels then share two or three
levels. Tukey's weight (1 - (r/k)^2)^2 must stay high for the neighbouring levels (0.70 at 1 mm),
or ICP snaps the plane onto one level and keeps it there.
Gross outliers (mixed pixels at occluding edges, skin beyond the template, the black surround)
are further off than that and get zero weight.

Why the walls go on above the top face: ICP matches each point to its nearest template point. A
top-face point near an edge whose noise puts it below the face is nearer the wall, whose normal is
horizontal, so it says nothing about the height; one whose noise puts it above had only the face
to go to. So the noise pulled the fit toward the camera, the more the noisier the depth: on a
synthetic ring with independent noise along the rays, +0.10 mm at sigma 1 mm and +0.31 mm at
sigma 2 mm (+0.06 and +0.23 at 35 deg), and on the simulator's 400P rings the entry points were
0.095 mm too near on average. Each wall goes on above the face as far as a correspondence can
reach, so a point above an edge has the same way out as one below. Nothing is there, and a
point on the face itself stays matched as before (WALL_STEP_MM says how). With it the same
synthetic rings give -0.04 and -0.10 mm (-0.04 and -0.07 at 35 deg), a third of the pull and
the other way. Adding the skin around the ring to the template cancels the pull as well, but
only where the skin lies at the ring's base: 0.5 mm higher (a padded surround) or 0.3 mm lower
(a curved body) moved the height by +0.14 and -0.09 mm, so the template does not assume where
the skin is.

Point-to-plane on a flat annulus is free to slide sideways, so the lateral centre is not taken from
ICP: the caller keeps the gray-edge centre and uses ICP for the plane (normal and height) and for
its residuals, which the gates check.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import open3d as o3d

from ringlocd.geometry import RING

# Point-to-plane residuals use the template's normals, so its flat faces need not be sampled
# finely; 0.7 mm and 0.5 mm gave the same bench figures, 0.7 mm is faster.
TEMPLATE_STEP_MM = 0.7
TUKEY_K_MM = 2.5
MAX_CORRESPONDENCE_MM = 3.0
WALL_ABOVE_MM = MAX_CORRESPONDENCE_MM  # the walls go on this far above the top face (docstring)
# A wall's normals are horizontal, so it only has to be there for a point to be matched to it:
# at 1 mm the walls, twice as tall, cost what they did at TEMPLATE_STEP_MM, and the height on the
# synthetic rings of the docstring moved by less than 0.01 mm. The step divides RING.height_mm,
# so the wall's samples lie evenly about the face's height (2.5 and 3.5 mm): the face's points
# beyond its outermost samples (0.7 mm inside the rim), which go to the wall in either template,
# are then matched below and above the face alike. A 0.7 mm step put a sample at 3.15 mm and took
# 6.6 % of the face's points instead of 2.8 %.
WALL_STEP_MM = 1.0
MAX_ITERATIONS = 5  # it starts from the fit, so the normal settles within a few steps
# The source is thinned to one point per voxel: neighbouring depth pixels carry correlated noise,
# so they add time more than information.
SOURCE_VOXEL_MM = 0.8
SOURCE_RADIUS_MM = RING.outer_radius_mm + 2.5  # ROI points further from the axis are not the ring


def _disc(r0: float, r1: float, z: float, step: float) -> tuple[np.ndarray, np.ndarray]:
    pts = []
    for r in np.arange(max(r0, step / 2), r1, step):
        n = max(6, round(2 * np.pi * r / step))
        a = np.arange(n) * (2 * np.pi / n)
        pts.append(np.column_stack([r * np.cos(a), r * np.sin(a), np.full(n, z)]))
    p = np.vstack(pts)
    return p, np.tile([0.0, 0.0, 1.0], (len(p), 1))


def _wall(
    r: float, z0: float, z1: float, step: float, outward: float
) -> tuple[np.ndarray, np.ndarray]:
    n = round(2 * np.pi * r / step)
    a = np.arange(n) * (2 * np.pi / n)
    zs = np.arange(z0 + step / 2, z1, step)
    aa, zz = np.meshgrid(a, zs)
    p = np.column_stack([r * np.cos(aa.ravel()), r * np.sin(aa.ravel()), zz.ravel()])
    nrm = np.column_stack([np.cos(aa.ravel()), np.sin(aa.ravel()), np.zeros(aa.size)]) * outward
    return p, nrm


@lru_cache(maxsize=1)
def ring_template() -> o3d.geometry.PointCloud:
    """The CAD ring plus the skin through its hole, in the ring frame (mm), its walls continued
    WALL_ABOVE_MM above the top face (module docstring).

    Ring frame: origin at the entry point, z along the ring axis toward the camera, so the top face
    is at z = RING.height_mm. Built once per process.
    """
    h, ro, ri, s = RING.height_mm, RING.outer_radius_mm, RING.hole_radius_mm, TEMPLATE_STEP_MM
    parts = [
        _disc(ri, ro, h, s),
        _wall(ro, 0.0, h + WALL_ABOVE_MM, WALL_STEP_MM, 1.0),
        _wall(ri, 0.0, h + WALL_ABOVE_MM, WALL_STEP_MM, -1.0),
        _disc(0.0, ri, 0.0, s),
    ]
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.vstack([p for p, _ in parts]))
    pcd.normals = o3d.utility.Vector3dVector(np.vstack([n for _, n in parts]))
    return pcd


@dataclass(frozen=True)
class Registration:
    """ICP's answer: the ring-to-camera pose, and how well the cloud fits the template."""

    pose: np.ndarray  # 4x4, ring frame -> camera frame
    fitness: float  # fraction of source points with a correspondence within MAX_CORRESPONDENCE
    rmse_mm: float  # RMS of those correspondences
    points: int  # source points used


def pose_matrix(entry: np.ndarray, normal: np.ndarray, e1: np.ndarray) -> np.ndarray:
    """The 4x4 ring-to-camera pose with the ring's z along ``normal`` and x along ``e1``."""
    t = np.eye(4)
    t[:3, 0] = e1
    t[:3, 1] = np.cross(normal, e1)
    t[:3, 2] = normal
    t[:3, 3] = entry
    return t


def register(cloud: np.ndarray, initial_pose: np.ndarray) -> Registration:
    """Refine ``initial_pose`` (ring to camera) by Tukey point-to-plane ICP of ``cloud`` (N, 3)."""
    # Open3D's multi-threaded reductions sum in a varying order, which changes the last bits of
    # the pose from run to run. One thread makes ICP bit-reproducible; parallelism comes from
    # running rings side by side instead (see locate.py).
    o3d.utility.set_max_threads(1)
    inv = np.linalg.inv(initial_pose)
    local = cloud @ inv[:3, :3].T + inv[:3, 3]
    near = np.hypot(local[:, 0], local[:, 1]) < SOURCE_RADIUS_MM
    near &= np.abs(local[:, 2] - RING.height_mm / 2) < RING.height_mm + 3.0
    source = o3d.geometry.PointCloud()
    source.points = o3d.utility.Vector3dVector(np.ascontiguousarray(cloud[near]))
    source = source.voxel_down_sample(SOURCE_VOXEL_MM)
    reg = o3d.pipelines.registration
    result = reg.registration_icp(
        source,
        ring_template(),
        MAX_CORRESPONDENCE_MM,
        inv,
        reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=TUKEY_K_MM)),
        reg.ICPConvergenceCriteria(
            relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=MAX_ITERATIONS
        ),
    )
    pose = np.linalg.inv(np.asarray(result.transformation))
    return Registration(pose, float(result.fitness), float(result.inlier_rmse), int(near.sum()))
