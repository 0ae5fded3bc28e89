"""Camera-to-base extrinsic calibration from a checkerboard at a known pose (OpenCV PnP).

The marker: a flat checkerboard of ``squares = (nx, ny)`` squares of side ``square_m`` placed
at a known pose ``T_base_board`` (on a fixture, or measured by touching it with the robot).
Board frame: origin at the pattern centre on its top surface, x along the ``nx`` squares,
z out of the board; square ``(a, b)`` (a counted along +x from the -x edge, b along +y) is
black iff ``a + b`` is even (the same convention the sim's calibration scene renders).

:func:`calibrate_extrinsic` detects the ``(nx-1) x (ny-1)`` inner corners in the RGB image
(``cv2.findChessboardCornersSB``, sub-pixel; classic detector + ``cornerSubPix`` as a
fallback), resolves the corner order (OpenCV may start the grid at any corner: of the four
orderings the two mirrored ones put the board's back to the camera, and of the two turned by
pi only one shows a black square (0, 0) in the image -- hence ``nx + ny`` must be odd), solves
PnP (``cv2.solvePnP`` iterative + LM refinement) for ``T_camera_board`` and returns
``T_base_camera = T_base_board @ inv(T_camera_board)`` in the OpenCV optical frame
(x right, y down, z forward), with the RMS reprojection error.

The extrinsic is configuration: YAML ``{parent: base, child: camera, translation: [x, y, z],
rotation_quat_wxyz: [w, x, y, z]}`` (:func:`save_extrinsic` / :func:`load_extrinsic`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bidex_perception.cloud import intrinsics_matrix


class CalibrationError(ValueError):
    """The marker was not found or the pose could not be solved (the message says why)."""


@dataclass(frozen=True)
class Checkerboard:
    squares: tuple[int, int] = (9, 6)
    square_m: float = 0.04

    def __post_init__(self) -> None:
        if min(self.squares) < 3 or self.square_m <= 0:
            raise ValueError("a checkerboard needs >= 3 squares per side and a positive size")
        if sum(self.squares) % 2 == 0:
            raise ValueError("nx + ny must be odd, else the board looks the same turned by pi")

    @property
    def pattern_size(self) -> tuple[int, int]:
        """Inner corners per row and per column, as OpenCV wants them."""
        return self.squares[0] - 1, self.squares[1] - 1

    def corner_points(self) -> np.ndarray:
        """(K, 3) inner corners in the board frame, row-major: x fastest, then y."""
        nx, ny = self.squares
        s = self.square_m
        i, j = np.meshgrid(np.arange(1, nx), np.arange(1, ny))
        return np.column_stack([(i.ravel() - nx / 2) * s, (j.ravel() - ny / 2) * s,
                                np.zeros(i.size)])  # fmt: skip

    def square_center(self, a: int, b: int) -> np.ndarray:
        nx, ny = self.squares
        return np.array([(a + 0.5 - nx / 2) * self.square_m, (b + 0.5 - ny / 2) * self.square_m,
                         0.0])  # fmt: skip


@dataclass
class CalibrationResult:
    T_base_camera: np.ndarray  # 4x4, OpenCV optical frame
    T_camera_board: np.ndarray
    reprojection_rms_px: float
    reprojection_max_px: float
    n_corners: int
    corners_px: np.ndarray = field(repr=False)  # (K, 2) in corner_points order

    def report(self, T_true: np.ndarray | None = None) -> dict:
        """Summary dict; with the true extrinsic also the translation/rotation error."""
        out = {"n_corners": self.n_corners,
               "reprojection_rms_px": round(self.reprojection_rms_px, 4),
               "reprojection_max_px": round(self.reprojection_max_px, 4)}  # fmt: skip
        if T_true is not None:
            out.update(extrinsic_error(self.T_base_camera, T_true))
        return out


def extrinsic_error(T_est: np.ndarray, T_true: np.ndarray) -> dict:
    """Translation [mm] and rotation [deg] difference between two 4x4 poses."""
    T_est, T_true = np.asarray(T_est, float), np.asarray(T_true, float)
    dR = T_est[:3, :3] @ T_true[:3, :3].T
    angle = math.degrees(math.acos(float(np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0))))
    return {"translation_error_mm": round(float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))
                                          * 1e3, 3),
            "rotation_error_deg": round(angle, 4)}  # fmt: skip


def _cv2():
    try:
        import cv2
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("calibration needs OpenCV: pip install opencv-python-headless") from err
    return cv2


def detect_corners(rgb: np.ndarray, board: Checkerboard) -> np.ndarray | None:
    """(K, 2) sub-pixel inner corners in OpenCV's order, or None when the board is not found."""
    cv2 = _cv2()
    img = np.asarray(rgb)
    if img.ndim != 3 or img.shape[2] != 3 or img.size == 0:
        raise ValueError(f"rgb must be an (H, W, 3) image, got {img.shape}")
    gray = cv2.cvtColor(np.ascontiguousarray(img, dtype=np.uint8), cv2.COLOR_RGB2GRAY)
    size = board.pattern_size
    ok, corners = cv2.findChessboardCornersSB(gray, size, flags=cv2.CALIB_CB_ACCURACY)
    if not ok:
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        ok, corners = cv2.findChessboardCorners(gray, size, flags=flags)
        if not ok:
            return None
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
        corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), criteria)
    return corners.reshape(-1, 2).astype(np.float64)


def _orderings(corners: np.ndarray, size: tuple[int, int]):
    grid = corners.reshape(size[1], size[0], 2)
    for flip_rows in (False, True):
        for flip_cols in (False, True):
            g = grid[::-1] if flip_rows else grid
            g = g[:, ::-1] if flip_cols else g
            yield g.reshape(-1, 2)


def _to_T(rvec, tvec) -> np.ndarray:
    cv2 = _cv2()
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, float))[0]
    T[:3, 3] = np.asarray(tvec, float).ravel()
    return T


def calibrate_extrinsic(
    rgb: np.ndarray, intrinsics, board: Checkerboard, T_base_board: np.ndarray, dist_coeffs=None
) -> CalibrationResult:
    """Estimate ``T_base_camera`` from one image of ``board`` lying at ``T_base_board``."""
    cv2 = _cv2()
    K = intrinsics_matrix(intrinsics)
    dist = np.zeros(5) if dist_coeffs is None else np.asarray(dist_coeffs, float)
    corners = detect_corners(rgb, board)
    if corners is None:
        raise CalibrationError(f"checkerboard with {board.pattern_size} inner corners not found")
    obj = board.corner_points()
    gray = np.asarray(rgb, dtype=np.float64).mean(2)
    best = None
    for img_pts in _orderings(corners, board.pattern_size):
        ok, rvec, tvec = cv2.solvePnP(obj, img_pts, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            continue
        rvec, tvec = cv2.solvePnPRefineLM(obj, img_pts, K, dist, rvec, tvec)
        proj = cv2.projectPoints(obj, rvec, tvec, K, dist)[0].reshape(-1, 2)
        err = np.linalg.norm(proj - img_pts, axis=1)
        T = _to_T(rvec, tvec)
        if T[2, 3] <= 0 or T[2, 2] >= 0:
            continue  # board behind the camera, or seen from behind (a mirrored ordering)
        # Colour check: square (0, 0) must be black (darker than square (1, 0)).
        sq = np.array([board.square_center(0, 0), board.square_center(1, 0)])
        uv = cv2.projectPoints(sq, rvec, tvec, K, dist)[0].reshape(-1, 2)
        uvi = np.clip(np.round(uv).astype(int), 0, [gray.shape[1] - 1, gray.shape[0] - 1])
        dark_ok = gray[uvi[0, 1], uvi[0, 0]] < gray[uvi[1, 1], uvi[1, 0]]
        key = (not dark_ok, float(np.sqrt(np.mean(err**2))))
        if best is None or key < best[0]:
            best = (key, T, err, img_pts)
    if best is None:
        raise CalibrationError("PnP failed for every corner ordering")
    (not_dark, rms), T_cam_board, err, img_pts = best
    if not_dark:
        raise CalibrationError("board orientation ambiguous: square (0, 0) does not look black")
    T_base_board = np.asarray(T_base_board, dtype=float)
    T_base_cam = T_base_board @ np.linalg.inv(T_cam_board)
    return CalibrationResult(T_base_cam, T_cam_board, rms, float(err.max()), len(obj), img_pts)


# ----------------------------------------------------------------------------------- YAML


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R).as_quat(scalar_first=True)
    return q if q[0] >= 0 else -q


def save_extrinsic(path: str | Path, T: np.ndarray, parent: str = "base", child: str = "camera",
                   extra: dict | None = None) -> Path:  # fmt: skip
    """Write ``T`` (4x4 parent <- child) as the extrinsic YAML; ``extra`` adds e.g. a report."""
    import yaml

    T = np.asarray(T, dtype=float)
    _check_rigid(T)
    data = {"parent": parent, "child": child,
            "translation": [float(v) for v in T[:3, 3]],
            "rotation_quat_wxyz": [float(v) for v in _quat_wxyz(T[:3, :3])]}  # fmt: skip
    if extra:
        data.update({k: v for k, v in extra.items() if k not in data})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def load_extrinsic(path: str | Path, parent: str = "base", child: str = "camera") -> np.ndarray:
    """Read the extrinsic YAML into a 4x4 ``T_parent_child``; checks frames and the quaternion."""
    import yaml
    from scipy.spatial.transform import Rotation

    data = yaml.safe_load(Path(path).read_text())
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping")
    missing = {"parent", "child", "translation", "rotation_quat_wxyz"} - set(data)
    if missing:
        raise ValueError(f"{path}: missing keys {sorted(missing)}")
    if (data["parent"], data["child"]) != (parent, child):
        raise ValueError(f"{path}: transform is {data['parent']} <- {data['child']}, "
                         f"expected {parent} <- {child}")  # fmt: skip
    t = np.asarray(data["translation"], dtype=float)
    q = np.asarray(data["rotation_quat_wxyz"], dtype=float)
    if t.shape != (3,) or q.shape != (4,) or not (np.isfinite(t).all() and np.isfinite(q).all()):
        raise ValueError(f"{path}: translation needs 3 and rotation_quat_wxyz 4 finite numbers")
    norm = np.linalg.norm(q)
    if abs(norm - 1.0) > 1e-3:
        raise ValueError(f"{path}: rotation_quat_wxyz is not a unit quaternion (|q| = {norm:.4g})")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q / norm, scalar_first=True).as_matrix()
    T[:3, 3] = t
    return T


def _check_rigid(T: np.ndarray) -> None:
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError("extrinsic must be a finite 4x4 matrix")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("extrinsic rotation is not a proper rotation matrix")
