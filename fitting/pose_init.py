"""A rigid start for the first frame of a take or a lost track: open3d's point-to-plane
ICP (Tukey kernel) of the rig's face onto the near part of the depth, coarse to fine."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from capture.messages import CameraCalibration
from fitting.fit_geometry import FitGeometry
from fitting.geometry import axis_angle_to_matrix, matrix_to_axis_angle

F64 = npt.NDArray[np.float64]


def coarse_pose(
    geo: FitGeometry,
    calibration: CameraCalibration,
    depth_mm: npt.NDArray[np.uint16],
    pose0: F64,
    weights: F64,
    *,
    min_depth_mm: float,
    max_depth_mm: float,
    distances_mm: tuple[float, ...] = (40.0, 15.0, 6.0),
) -> F64:
    """The head pose that rigidly fits the rig at ``weights`` to the depth, from ``pose0``
    (returned as it is when the depth has fewer than 100 valid pixels). ``distances_mm``: the
    ICP's correspondence distance per stage; the 40 mm stage is a search for a start far
    off, and from a near start (the previous frame of a slow head turn) it can slide the
    face to another minimum (tracking starts leave it out)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    h, w = depth_mm.shape
    cal = calibration.scaled(w, h)
    z = depth_mm.astype(np.float64)
    vv, uu = np.nonzero((z > min_depth_mm) & (z < max_depth_mm))
    if vv.size < 100:
        return pose0
    zz = z[vv, uu]
    pts = np.stack([(uu - cal.cx) / cal.fx * zz, (vv - cal.cy) / cal.fy * zz, zz], axis=1)
    # the near part of the scene: the face is what is closest to the camera
    near = zz < np.percentile(zz, 2) + 250.0
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[near][::3]))
    target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=8.0, max_nn=20))
    target.orient_normals_towards_camera_location(np.zeros(3))
    fv = geo.box_vertices
    pose = np.asarray(pose0, dtype=np.float64).copy()
    for dist in distances_mm:
        rot = axis_angle_to_matrix(pose[:3])
        src = o3d.geometry.PointCloud(
            o3d.utility.Vector3dVector(geo.vertices(weights)[fv] @ rot.T + pose[3:])
        )
        res = reg.registration_icp(
            src, target, dist, np.eye(4),
            reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist / 2)),
            reg.ICPConvergenceCriteria(max_iteration=30),
        )  # fmt: skip
        dlt = np.asarray(res.transformation)
        pose = np.concatenate(
            [matrix_to_axis_angle(dlt[:3, :3] @ rot), dlt[:3, :3] @ pose[3:] + dlt[:3, 3]]
        )
    return pose
