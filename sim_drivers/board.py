"""The calibration board scene: a flat ChArUco board lying on a grey table, so that a
hand-eye calibration runs on the simulator and its result can be checked against
the simulator's truth.

The pattern is exactly OpenCV's: ``cv2.aruco.CharucoBoard((squares_x, squares_y),
square_m, marker_m, dictionary).generateImage(...)`` drawn at a resolution where one
image pixel is one *cell* (a whole number of cells per square and per marker bit), then
turned into flat quads (two triangles each, one per rectangle of equal pixels) of a
white (albedo 0.9) and a black (0.05) matte material. Cell size: a square is ``n``
cells and a marker ``(marker bits + 2 border bits) * k`` cells with ``n`` minus that
even (the marker sits centred in its square), e.g. 8 cells a square for the default
4x4 markers at marker/square = 0.75 (6 cells a marker, one cell of margin each
side). A marker/square ratio with no such ``n <= MAX_CELLS_PER_SQUARE`` is refused.

Frames (metres, degrees):

- World: z up; the board's top face lies in the plane ``z = z_m``, its centre at
  ``(center_xy, z_m)``, turned ``yaw_deg`` about world z (counter-clockwise seen from
  above) about that centre. With yaw 0 the board's x runs along world +x and its y
  along world -y, so a camera of the default :class:`~sim_drivers.paths.StaticView`
  (image x along world +x) sees the board upright, as the pattern image shows it.
- Board: OpenCV's board frame. Origin at the board's outer top-left corner as the
  pattern image shows it, x along the image's columns (``squares_x`` squares), y along
  its rows (``squares_y``), z = x cross y, which points into the board (down into the
  table). ``board.getChessboardCorners()`` ``(N, 3)`` are ``(x, y, 0)`` points of the
  top face; ChArUco corner id ``i`` is row ``i // (squares_x - 1)``, column
  ``i % (squares_x - 1)`` of the inner corners.
- Truth: :class:`BoardTruth` carries ``T_world_board`` (board-frame points to world)
  and, per frame, ``T_camera_board`` = ``inv(T_world_camera) @ T_world_board`` in the
  camera optical frame (x right, y down, z forward).

The table (``table: true``) is a 3 m square of grey (albedo 0.45) 3 mm under the board,
so the background is not empty. Nothing in the scene is a target: every mesh has
``instance_id`` 0 and the profile has no classes (``sim_drivers.classes``), so dataset
export refuses it. The scene is the same for every seed; the seed draws only the
sensor noise and the path's pose noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import Any

import cv2
import numpy as np

from drivers.errors import ConfigError
from sim_drivers.render import RenderBuffers, Renderer
from sim_drivers.scene import (
    FrameTruth,
    Material,
    Mesh,
    Part,
    Scene,
    SceneProfile,
    params_from_dict,
    project,
    transform_points,
)

#: albedos (display space, see :class:`~sim_drivers.scene.Material`): a printed board's
#: paper and toner, and a grey table that is neither
WHITE_RGB = (0.9, 0.9, 0.9)
BLACK_RGB = (0.05, 0.05, 0.05)
TABLE_RGB = (0.45, 0.45, 0.45)
#: the table's top is this far under the board's top face (a board's thickness)
TABLE_GAP_M = 0.003
#: side of the square table, centred on the board
TABLE_SIZE_M = 3.0
#: ArUco border bits OpenCV draws round a marker's data bits
BORDER_BITS = 1
#: the finest pattern drawn: a square is at most this many cells (the image at most
#: 20 squares times this many pixels a side)
MAX_CELLS_PER_SQUARE = 240


def dictionary_names() -> tuple[str, ...]:
    """Every predefined ArUco dictionary of this OpenCV (``"DICT_4X4_50"``, ...)."""
    return tuple(sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_")))


def marker_cells(dictionary: str) -> int:
    """Cells across a marker of ``dictionary`` at one cell a bit: its data bits plus
    :data:`BORDER_BITS` on each side (6 for a 4x4 dictionary)."""
    return _dictionary(dictionary).markerSize + 2 * BORDER_BITS


def pattern_cells(square_mm: float, marker_mm: float, dictionary: str) -> tuple[int, int] | None:
    """``(n, k)``: the fewest cells ``n`` a square that draws a marker of
    ``marker_mm / square_mm`` of it in whole cells, ``k`` cells a bit, centred (``n``
    minus the marker's cells even); None if no ``n <= MAX_CELLS_PER_SQUARE`` does."""
    m = marker_cells(dictionary)
    ratio = marker_mm / square_mm
    for n in range(m + 1, MAX_CELLS_PER_SQUARE + 1):
        k = round(ratio * n / m)
        # a marker within 1e-6 of a cell of the grid (floats of a config: 22.5 / 30)
        if k >= 1 and m * k < n and (n - m * k) % 2 == 0 and abs(ratio * n - m * k) < 1e-6:
            return n, k
    return None


def _working_markers_mm(square_mm: float, marker_mm: float, dictionary: str, count: int = 4) -> list[str]:
    """The ``count`` marker sizes nearest ``marker_mm`` that draw in whole cells with
    ``square_mm`` and are round to 0.01 mm, as ``"22.5 (6 of 8 cells)"``."""
    m = marker_cells(dictionary)
    found: dict[float, str] = {}
    for n in range(m + 1, MAX_CELLS_PER_SQUARE + 1):
        for k in range(1, (n - 1) // m + 1):
            if (n - m * k) % 2:
                continue
            mm = square_mm * m * k / n
            if abs(mm - round(mm, 2)) < 1e-9 and round(mm, 2) not in found:
                found[round(mm, 2)] = f"{round(mm, 2):g} ({m * k} of {n} cells)"
    nearest = sorted(found, key=lambda mm: abs(mm - marker_mm))[:count]
    return [found[mm] for mm in sorted(nearest)]


@lru_cache(maxsize=64)
def _dictionary(name: str) -> cv2.aruco.Dictionary:
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


@dataclass(frozen=True)
class BoardSceneParams:
    """Parameters of the board scene (the ``scene:`` mapping of a ``sim`` camera).

    Attributes:
        squares_x, squares_y: chessboard squares along the board's x (the pattern
            image's columns) and y (its rows), 2..20 each.
        square_mm: side of a square, 5..200 mm.
        marker_mm: side of an ArUco marker (its black border included), less than
            ``square_mm``; marker/square must draw in whole cells (module docstring).
        dictionary: the ``cv2.aruco`` predefined dictionary (``"DICT_4X4_50"``,
            ``"DICT_5X5_100"``, ...), with at least one marker per white square.
        center_xy: world ``(x, y)`` of the board's centre, metres.
        z_m: world height of the board's top face, metres.
        yaw_deg: the board's turn about world z (about its centre), degrees.
        table: a grey table 3 mm under the board (else the board floats in nothing).
        light_elevation_deg, light_azimuth_deg: direction of the sun light: degrees
            above the horizon (10..90) and counter-clockwise from world +x. The default
            lights the board from the camera's side, at 55 degrees, so white reads
            ~230 and black ~13 of 255.
    """

    squares_x: int = 7
    squares_y: int = 5
    square_mm: float = 30.0
    marker_mm: float = 22.5
    dictionary: str = "DICT_4X4_50"
    center_xy: tuple[float, float] = (0.0, 0.0)
    z_m: float = 0.0
    yaw_deg: float = 0.0
    table: bool = True
    light_elevation_deg: float = 55.0
    light_azimuth_deg: float = -120.0

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None, prefix: str = "camera.scene") -> BoardSceneParams:
        """Validated parameters from a config mapping; ``ConfigError("<prefix>.<key>", ...)``."""
        return params_from_dict(cls, d, prefix, "board scene parameter")

    def _validate(self, prefix: str) -> None:
        def bad(key: str, problem: str) -> ConfigError:
            return ConfigError(f"{prefix}.{key}", problem)

        for key in ("squares_x", "squares_y"):
            if not 2 <= getattr(self, key) <= 20:
                raise bad(key, f"must be in 2..20, got {getattr(self, key)}")
        if not 5.0 <= self.square_mm <= 200.0:
            raise bad("square_mm", f"must be in [5.0, 200.0], got {self.square_mm}")
        if not 0.0 < self.marker_mm < self.square_mm:
            raise bad("marker_mm", f"must be in (0, square_mm = {self.square_mm}), got {self.marker_mm}")
        names = dictionary_names()
        if self.dictionary not in names:
            some = ", ".join(n for n in names if n.endswith("_50") or n == "DICT_APRILTAG_36h11")
            raise bad(
                "dictionary",
                f"unknown ArUco dictionary {self.dictionary!r} (e.g. {some}; any cv2.aruco.DICT_*)",
            )
        n_markers = self.squares_x * self.squares_y // 2
        size = _dictionary(self.dictionary).bytesList.shape[0]
        if n_markers > size:
            raise bad(
                "dictionary",
                f"{self.dictionary} has {size} markers, a {self.squares_x}x{self.squares_y} board needs "
                f"{n_markers}; choose a larger one (e.g. DICT_4X4_250)",
            )
        if not all(map(math.isfinite, self.center_xy)) or max(map(abs, self.center_xy)) > 100.0:
            raise bad("center_xy", f"must be within 100 m of the origin, got {list(self.center_xy)}")
        if not -10.0 <= self.z_m <= 10.0:
            raise bad("z_m", f"must be in [-10.0, 10.0], got {self.z_m}")
        if not -360.0 <= self.yaw_deg <= 360.0:
            raise bad("yaw_deg", f"must be in [-360.0, 360.0], got {self.yaw_deg}")
        if not 10.0 <= self.light_elevation_deg <= 90.0:
            raise bad("light_elevation_deg", f"must be in [10.0, 90.0], got {self.light_elevation_deg}")
        if not -360.0 <= self.light_azimuth_deg <= 360.0:
            raise bad("light_azimuth_deg", f"must be in [-360.0, 360.0], got {self.light_azimuth_deg}")
        if pattern_cells(self.square_mm, self.marker_mm, self.dictionary) is None:
            m = marker_cells(self.dictionary)
            works = ", ".join(_working_markers_mm(self.square_mm, self.marker_mm, self.dictionary))
            raise bad(
                "marker_mm",
                f"marker_mm {self.marker_mm:g} / square_mm {self.square_mm:g} puts {self.dictionary}'s "
                f"markers ({m} bits across, border included) off a whole-cell grid: a marker must be {m}k "
                f"of n cells a square (k cells a bit, n - {m}k even, n <= {MAX_CELLS_PER_SQUARE}), e.g. {m} "
                f"of {m + 2}; with square_mm {self.square_mm:g}, marker_mm {works} work",
            )

    @property
    def square_m(self) -> float:
        return self.square_mm / 1000.0

    @property
    def marker_m(self) -> float:
        return self.marker_mm / 1000.0

    def opencv_board(self) -> cv2.aruco.CharucoBoard:
        """The ``cv2.aruco.CharucoBoard`` these parameters describe (lengths in metres)."""
        return charuco_board(self.squares_x, self.squares_y, self.square_m, self.marker_m, self.dictionary)


def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return (
        isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and math.isfinite(v)
    )


def charuco_board(
    squares_x: int, squares_y: int, square_m: float, marker_m: float, dictionary: str
) -> cv2.aruco.CharucoBoard:
    """OpenCV's ChArUco board: ``squares_x`` x ``squares_y`` squares of ``square_m``,
    markers of ``marker_m`` (metres) from the predefined ``dictionary`` (a name)."""
    return cv2.aruco.CharucoBoard((squares_x, squares_y), square_m, marker_m, _dictionary(dictionary))


@dataclass(frozen=True)
class BoardTruth:
    """The board, the scene's one target object, and per frame its pose in the camera.

    Attributes:
        T_world_board: ``(4, 4)`` board-frame points to world (module docstring).
        squares_x, squares_y, square_m, marker_m, dictionary: the board, as
            ``cv2.aruco.CharucoBoard`` takes it (lengths in metres).
        T_camera_board: ``(4, 4)`` board-frame points to the camera optical frame,
            ``inv(T_world_camera) @ T_world_board``, in a frame's truth; None in the
            scene's.
        corners_uv: ``(N, 2)`` float64 pinhole projection ``(u, v)`` (top-left pixel's
            centre at (0, 0)) of the ``N = (squares_x - 1)(squares_y - 1)`` inner
            corners in ChArUco id order, wherever they fall (in or out of the image,
            hidden or not); None in the scene's truth.
    """

    T_world_board: np.ndarray
    squares_x: int
    squares_y: int
    square_m: float
    marker_m: float
    dictionary: str
    T_camera_board: np.ndarray | None = None
    corners_uv: np.ndarray | None = None

    def opencv_board(self) -> cv2.aruco.CharucoBoard:
        """The ``cv2.aruco.CharucoBoard`` of this board."""
        return charuco_board(self.squares_x, self.squares_y, self.square_m, self.marker_m, self.dictionary)

    @property
    def corners_board(self) -> np.ndarray:
        """``(N, 3)`` float64 inner corners in the board frame, in ChArUco id order
        (``board.getChessboardCorners()``)."""
        n_x, n_y = self.squares_x - 1, self.squares_y - 1
        j, i = np.meshgrid(np.arange(1, n_x + 1), np.arange(1, n_y + 1))
        return np.stack([j.ravel(), i.ravel(), np.zeros(n_x * n_y)], axis=1) * self.square_m

    @property
    def corners_world(self) -> np.ndarray:
        """``(N, 3)`` float64 inner corners in the world, in ChArUco id order."""
        return transform_points(self.T_world_board, self.corners_board)


def board_pose(params: BoardSceneParams) -> np.ndarray:
    """``(4, 4)`` T_world_board of a board of ``params`` (module docstring): board x
    along world x turned by ``yaw_deg``, board y along world -y turned alike, board z
    down, the board's centre at ``(center_xy, z_m)``."""
    yaw = math.radians(params.yaw_deg)
    c, s = math.cos(yaw), math.sin(yaw)
    R_yaw = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    R = R_yaw @ np.diag([1.0, -1.0, -1.0])  # face up: board y and z opposite world y and z
    centre_board = 0.5 * np.array(
        [params.squares_x * params.square_m, params.squares_y * params.square_m, 0.0]
    )
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.array([*params.center_xy, params.z_m]) - R @ centre_board
    return T


def pattern_image(params: BoardSceneParams) -> tuple[np.ndarray, float]:
    """OpenCV's pattern at one pixel a cell: ``(image, cell_m)``, the ``(squares_y * n,
    squares_x * n)`` uint8 image (0 black, 255 white; row = board y, column = board x)
    and the side of a cell in metres. ``RuntimeError`` if OpenCV's image is not exactly
    the dictionary's bits on the cell grid (it would not be what a detector expects)."""
    cells = pattern_cells(params.square_mm, params.marker_mm, params.dictionary)
    if cells is None:
        raise ValueError(f"marker_mm {params.marker_mm} / square_mm {params.square_mm} is not representable")
    n, k = cells
    board = params.opencv_board()
    image = board.generateImage(
        (params.squares_x * n, params.squares_y * n), marginSize=0, borderBits=BORDER_BITS
    )
    # what it must be: black squares, and white squares holding each marker's bits k x k
    # cells a bit, centred; its position from the board's own marker corners
    cell_m = params.square_m / n
    m = marker_cells(params.dictionary)
    expected = np.zeros_like(image)
    for marker_id, corners in zip(board.getIds().ravel(), board.getObjPoints(), strict=True):
        x0, y0 = (np.asarray(corners)[:, :2].min(axis=0) / cell_m).round().astype(int)
        sx, sy = x0 // n * n, y0 // n * n
        expected[sy : sy + n, sx : sx + n] = 255
        bits = cv2.aruco.generateImageMarker(
            _dictionary(params.dictionary), int(marker_id), m, borderBits=BORDER_BITS
        )
        expected[y0 : y0 + m * k, x0 : x0 + m * k] = np.kron(bits, np.ones((k, k), np.uint8))
    if image.shape != expected.shape or not np.array_equal(image, expected):
        differ = np.count_nonzero(image != expected) if image.shape == expected.shape else image.size
        raise RuntimeError(
            f"board: OpenCV {cv2.__version__}'s generateImage at {n} px a square is not the marker bits on "
            f"whole cells ({differ} pixels differ); the simulated board would not be OpenCV's"
        )
    return image, cell_m


def pattern_rectangles(image: np.ndarray) -> np.ndarray:
    """``(R, 5)`` int64 rectangles ``(col0, row0, col1, row1, value)`` (ends exclusive)
    that tile a 2D ``image`` with regions of one value: runs of equal pixels in a row,
    merged with the identical run of the rows below."""
    rects: list[tuple[int, int, int, int, int]] = []
    open_runs: dict[tuple[int, int, int], int] = {}  # (col0, col1, value) -> row0
    h, w = image.shape
    for row in range(h + 1):
        runs: set[tuple[int, int, int]] = set()
        if row < h:
            line = image[row]
            edges = np.flatnonzero(np.diff(line)) + 1
            starts = np.concatenate([[0], edges])
            ends = np.concatenate([edges, [w]])
            runs = {(int(a), int(b), int(line[a])) for a, b in zip(starts, ends, strict=True)}
        for run in [r for r in open_runs if r not in runs]:
            c0, c1, v = run
            rects.append((c0, open_runs.pop(run), c1, row, v))
        for run in runs:
            open_runs.setdefault(run, row)
    return np.array(sorted(rects, key=lambda r: (r[1], r[0])), dtype=np.int64).reshape(-1, 5)


def _quads_mesh(
    rects_m: np.ndarray, T: np.ndarray, part: Part, material: Material, category: str, up: np.ndarray
) -> Mesh:
    """One mesh of ``(R, 4)`` rectangles ``(x0, y0, x1, y1)`` in the plane z = 0 of the
    frame ``T`` maps to world, two triangles each, wound to face world ``up``."""
    x0, y0, x1, y1 = rects_m.T
    corners = np.stack(
        [np.stack([x0, y0], -1), np.stack([x1, y0], -1), np.stack([x1, y1], -1), np.stack([x0, y1], -1)], 1
    )
    local = np.concatenate([corners.reshape(-1, 2), np.zeros((4 * len(rects_m), 1))], axis=1)
    vertices = transform_points(T, local)
    base = 4 * np.arange(len(rects_m))[:, None]
    triangles = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]])
    if len(triangles):
        v = vertices[triangles[0]]
        if np.cross(v[1] - v[0], v[2] - v[0]) @ up < 0:  # one rigid frame: all alike
            triangles = triangles[:, ::-1].copy()
    normals = np.tile(up, (len(vertices), 1))
    return Mesh(vertices, triangles, part, material, category=category, normals=normals)


def build_board_scene(seed: int, params: BoardSceneParams | None = None) -> Scene:
    """The board (and table) for ``params``; the scene does not depend on ``seed``."""
    p = params or BoardSceneParams()
    p._validate("board")
    image, cell_m = pattern_image(p)
    T_world_board = board_pose(p)
    up = np.array([0.0, 0.0, 1.0])
    rects = pattern_rectangles(image)
    meshes = []
    for value, rgb, what in ((255, WHITE_RGB, "board_white"), (0, BLACK_RGB, "board_black")):
        sel = rects[rects[:, 4] == value, :4].astype(np.float64) * cell_m
        meshes.append(_quads_mesh(sel, T_world_board, Part.BOARD, Material(rgb, specular=0.0), what, up))
    centre = np.array([*p.center_xy, p.z_m])
    if p.table:
        half = 0.5 * TABLE_SIZE_M
        T_table = np.eye(4)
        T_table[:3, 3] = centre + (-half, -half, -TABLE_GAP_M)
        table = np.array([[0.0, 0.0, TABLE_SIZE_M, TABLE_SIZE_M]])
        meshes.append(_quads_mesh(table, T_table, Part.TABLE, Material(TABLE_RGB, specular=0.0), "table", up))
    elev, azim = math.radians(p.light_elevation_deg), math.radians(p.light_azimuth_deg)
    light = np.array([math.cos(elev) * math.cos(azim), math.cos(elev) * math.sin(azim), math.sin(elev)])
    truth = BoardTruth(
        T_world_board=T_world_board,
        squares_x=p.squares_x,
        squares_y=p.squares_y,
        square_m=p.square_m,
        marker_m=p.marker_m,
        dictionary=p.dictionary,
    )
    return Scene(
        profile="board",
        seed=int(seed),
        meshes=meshes,
        targets=[truth],
        light_dir=light,
        look_at=centre,
        params=p,
    )


def _rigid_inverse(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def board_frame_truth(scene: Scene, renderer: Renderer, buffers: RenderBuffers, seq: int) -> FrameTruth:
    """Ground truth of a render of a board scene: depth, ids, parts, and the board's
    :class:`BoardTruth` with its pose in the camera and its inner corners' pixels."""
    del renderer  # nothing here needs another cast
    T_world_camera = buffers.T_world_camera
    (board,) = scene.targets
    T_camera_board = _rigid_inverse(T_world_camera) @ board.T_world_board
    corners_uv = project(buffers.intrinsics, transform_points(T_camera_board, board.corners_board))
    depth = buffers.depth_m.copy()
    depth[~np.isfinite(depth)] = np.nan
    return FrameTruth(
        seq=seq,
        T_world_camera=T_world_camera,
        intrinsics=buffers.intrinsics,
        depth_m=depth,
        instance_ids=buffers.instance_ids,
        part_ids=buffers.part_ids,
        targets=(replace(board, T_camera_board=T_camera_board, corners_uv=corners_uv),),
    )


PROFILE = SceneProfile(
    name="board",
    params_from_dict=BoardSceneParams.from_dict,
    build=build_board_scene,
    truth=board_frame_truth,
    default_view=(0.35, 10.0),
)
