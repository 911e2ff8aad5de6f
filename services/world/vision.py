"""The overhead plan-view camera of the arm world (section II.C.1, Table I: 2500 channels).

The paper's robot sees "coarse vision from a fixed overhead camera": a 50 x 50 binary plan
view of the table, a pixel active where the arm or the block is seen. Rendering that with
PyBullet's TinyRenderer costs about 18 ms on the Panda's visual meshes, and 2500 rays about
20 ms, so this module rasterises the scene itself, from the *collision* geometry that the
physics uses:

- every collision shape PyBullet simulates as convex (a mesh becomes the convex hull of its
  vertices, a box is a box) is held as its convex hull: vertices and outward facet planes
  ``n . x <= d`` in its link's frame, computed once;
- per move, each hull is moved to its link's world pose, and for each pixel centre under it
  the vertical line through that centre is clipped against the planes: the line meets the
  body where ``max(lower) <= min(upper)``, and ``min(upper)`` is the body's top there;
- a z-buffer keeps, per pixel, the label of the top-most body (background, table, arm,
  block, obstruction), so occlusion is real: what lies under the table, or under an opaque
  obstruction, is not seen.

The camera is orthographic (a camera far above the table, looking straight down), which is
what "plan view" means; :meth:`PlanView.tiny_renderer_matrices` gives the same camera to
TinyRenderer so that a test can compare the two images. Image convention: row 0 is the far
edge of the window (+x, away from the robot), column 0 is the robot's left (+y).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

BACKGROUND, TABLE, ARM, BLOCK, OBSTRUCTION = 0, 1, 2, 3, 4
LABEL_NAMES = {BACKGROUND: "background", TABLE: "table", ARM: "arm", BLOCK: "block", OBSTRUCTION: "obstruction"}


@dataclass(frozen=True)
class Hull:
    """A convex body in its own frame: vertices (V, 3) and facet planes ``normals . x <= offsets``."""

    vertices: np.ndarray
    normals: np.ndarray
    offsets: np.ndarray

    def transformed(self, rot: np.ndarray, pos: np.ndarray) -> "Hull":
        normals = self.normals @ rot.T
        return Hull(self.vertices @ rot.T + pos, normals, self.offsets + normals @ pos)


def convex_hull(points: np.ndarray, eps: float = 1e-7) -> Hull:
    """The 3-D convex hull of ``points`` (incremental algorithm; run once per shape).

    No SciPy in the project's dependencies, and the hulls are small (a few hundred points), so
    a plain incremental hull with a visibility test per point is fast enough (milliseconds).
    """
    pts = np.unique(np.round(np.asarray(points, dtype=np.float64), 9), axis=0)
    if len(pts) < 4:
        raise ValueError("a convex hull needs at least 4 distinct points")
    centroid = pts.mean(axis=0)
    # An initial tetrahedron of extreme points, so that it is as far from degenerate as it gets.
    a = int(np.argmax(np.linalg.norm(pts - centroid, axis=1)))
    b = int(np.argmax(np.linalg.norm(pts - pts[a], axis=1)))
    ab = pts[b] - pts[a]
    c = int(np.argmax(np.linalg.norm(np.cross(pts - pts[a], ab), axis=1)))
    nrm = np.cross(ab, pts[c] - pts[a])
    d = int(np.argmax(np.abs((pts - pts[a]) @ nrm)))
    if abs((pts[d] - pts[a]) @ nrm) < eps * np.linalg.norm(nrm):
        raise ValueError("points are coplanar")
    if (pts[d] - pts[a]) @ nrm > 0:  # keep faces counter-clockwise seen from outside
        b, c = c, b
    faces = [(a, b, c), (a, d, b), (b, d, c), (c, d, a)]
    inner = pts[[a, b, c, d]].mean(axis=0)

    def plane(f):
        n = np.cross(pts[f[1]] - pts[f[0]], pts[f[2]] - pts[f[0]])
        n /= np.linalg.norm(n)
        return n, n @ pts[f[0]]

    planes = [plane(f) for f in faces]
    # Far points first: they swallow the interior early, so most points are skipped cheaply.
    order = np.argsort(-np.linalg.norm(pts - inner, axis=1))
    for i in order:
        if i in (a, b, c, d):
            continue
        p = pts[i]
        normals = np.array([pl[0] for pl in planes])
        offsets = np.array([pl[1] for pl in planes])
        visible = normals @ p - offsets > eps
        if not visible.any():
            continue
        edges = {(f[k], f[(k + 1) % 3]) for f, v in zip(faces, visible) if v for k in range(3)}
        horizon = [e for e in edges if (e[1], e[0]) not in edges]
        faces = [f for f, v in zip(faces, visible) if not v]
        planes = [pl for pl, v in zip(planes, visible) if not v]
        for e0, e1 in horizon:
            f = (e0, e1, int(i))
            faces.append(f)
            planes.append(plane(f))
    normals = np.array([pl[0] for pl in planes])
    offsets = np.array([pl[1] for pl in planes])
    # Coplanar triangles share one plane: keep each plane once (fewer planes, faster raster).
    key = np.round(np.c_[normals, offsets], 6)
    _, keep = np.unique(key, axis=0, return_index=True)
    used = np.unique(np.array(faces).ravel())
    return Hull(pts[used], normals[np.sort(keep)], offsets[np.sort(keep)])


def box_hull(half_extents) -> Hull:
    h = np.asarray(half_extents, dtype=np.float64)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
    normals = np.vstack([np.eye(3), -np.eye(3)])
    return Hull(corners, normals, np.r_[h, h])


@functools.lru_cache(maxsize=64)
def _obj_hull(path: str, scale: tuple) -> Hull:
    verts = []
    with open(path) as fh:
        for line in fh:
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
    return convex_hull(np.array(verts) * np.asarray(scale))


def quat_matrix(q) -> np.ndarray:
    """Rotation matrix of a PyBullet quaternion (x, y, z, w)."""
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass
class Piece:
    """One convex collision shape of one link, in the link's centre-of-mass frame."""

    body: int
    link: int
    label: int
    hull: Hull


def body_pieces(client, body: int, label: int) -> list[Piece]:
    """The convex collision shapes of every link of ``body`` (boxes and meshes)."""
    import pybullet as pb  # imported here so that importing this module starts nothing

    pieces = []
    for link in range(-1, client.getNumJoints(body)):
        for shape in client.getCollisionShapeData(body, link):
            geom, dims, fname, lpos, lorn = shape[2], shape[3], shape[4], shape[5], shape[6]
            if geom == pb.GEOM_BOX:
                hull = box_hull(np.asarray(dims) / 2)
            elif geom == pb.GEOM_MESH:
                hull = _obj_hull(fname.decode() if isinstance(fname, bytes) else fname, tuple(dims))
            else:
                raise NotImplementedError(f"plan view: collision geometry type {geom} of body {body}")
            hull = hull.transformed(quat_matrix(lorn), np.asarray(lpos))
            pieces.append(Piece(body, link, label, hull))
    return pieces


class PlanView:
    """The fixed overhead camera of section II.C.1: an orthographic plan view of the table.

    ``center`` and ``size`` (metres) frame the window on the table; :meth:`set_misalignment`
    shifts (metres) and rotates (radians, about the window's centre) the camera, a fault of
    the paper's title. Bodies are registered with a label; :meth:`capture` returns the label
    of the top-most body at each pixel centre.
    """

    def __init__(self, resolution: int = 50, center=(0.5, 0.0), size: float = 0.8):
        self.resolution = int(resolution)
        self.center = np.asarray(center, dtype=np.float64)
        self.size = float(size)
        self.pieces: list[Piece] = []
        self._packed = None
        self.set_misalignment()

    # -- the scene -------------------------------------------------------------------

    def add_body(self, client, body: int, label: int) -> None:
        self.pieces.extend(body_pieces(client, body, label))
        self._packed = None

    def remove_body(self, body: int) -> None:
        self.pieces = [pc for pc in self.pieces if pc.body != body]
        self._packed = None

    def _pack(self):
        """All pieces' planes and vertices in flat arrays, the form the kernel reads."""
        if self._packed is None:
            planes = [np.c_[pc.hull.normals, pc.hull.offsets] for pc in self.pieces]
            verts = [pc.hull.vertices for pc in self.pieces]
            self._packed = (
                np.ascontiguousarray(np.vstack(planes)),
                np.r_[0, np.cumsum([len(p) for p in planes])].astype(np.int64),
                np.ascontiguousarray(np.vstack(verts)),
                np.r_[0, np.cumsum([len(v) for v in verts])].astype(np.int64),
                np.array([pc.label for pc in self.pieces], dtype=np.int8),
            )
        return self._packed

    def poses(self, client) -> tuple[np.ndarray, np.ndarray]:
        """World rotation (P, 3, 3) and position (P, 3) of each piece's link frame."""
        frames: dict[tuple[int, int], tuple] = {}
        by_body: dict[int, set[int]] = {}
        for pc in self.pieces:
            by_body.setdefault(pc.body, set()).add(pc.link)
        for body, links in by_body.items():
            if -1 in links:
                frames[body, -1] = client.getBasePositionAndOrientation(body)
            moving = sorted(link for link in links if link >= 0)
            if moving:
                for link, st in zip(moving, client.getLinkStates(body, moving, computeForwardKinematics=1)):
                    frames[body, link] = (st[0], st[1])
        rots = np.empty((len(self.pieces), 3, 3))
        pos = np.empty((len(self.pieces), 3))
        for k, pc in enumerate(self.pieces):
            p, q = frames[pc.body, pc.link]
            rots[k] = quat_matrix(q)
            pos[k] = p
        return rots, pos

    # -- the camera ------------------------------------------------------------------

    def set_misalignment(self, shift=(0.0, 0.0), rotation: float = 0.0) -> None:
        self.shift = np.asarray(shift, dtype=np.float64)
        self.rotation = float(rotation)
        n, s = self.resolution, self.size
        c, si = np.cos(self.rotation), np.sin(self.rotation)
        self._up_axis = np.array([c, si])  # image "up": +x (away from the robot), rotated
        self._right_axis = np.array([si, -c])  # image "right": -y, rotated likewise
        self._origin = self.center + self.shift
        up = s / 2 - (np.arange(n) + 0.5) * s / n
        right = (np.arange(n) + 0.5) * s / n - s / 2
        self.pixel_x = self._origin[0] + up[:, None] * self._up_axis[0] + right[None, :] * self._right_axis[0]
        self.pixel_y = self._origin[1] + up[:, None] * self._up_axis[1] + right[None, :] * self._right_axis[1]
        self._frame = np.r_[self._origin, self._up_axis, self._right_axis, s].astype(np.float64)

    def capture(self, client) -> np.ndarray:
        """Labels (n, n) of the top-most body at each pixel centre (the fast kernel)."""
        rots, pos = self.poses(client)
        planes, pstart, verts, vstart, labels = self._pack()
        out = np.zeros((self.resolution, self.resolution), dtype=np.int8)
        top = np.full((self.resolution, self.resolution), -np.inf)
        _kernel()(planes, pstart, verts, vstart, labels, rots, pos, self.pixel_x, self.pixel_y, self._frame, out, top)
        return out

    def capture_reference(self, client) -> tuple[np.ndarray, np.ndarray]:
        """The same image by plain NumPy, piece by piece: the readable version, for tests."""
        rots, pos = self.poses(client)
        hulls = [(pc.hull.transformed(r, p), pc.label) for pc, r, p in zip(self.pieces, rots, pos)]
        return self.rasterise(hulls)

    def _pixel_range(self, xy: np.ndarray):
        """Rows and columns whose centres may lie under points ``xy`` (their bounding box)."""
        rel = xy - self._origin
        up = rel @ self._up_axis
        right = rel @ self._right_axis
        n, s = self.resolution, self.size
        r0 = int(np.floor((s / 2 - up.max()) * n / s - 0.5))
        r1 = int(np.ceil((s / 2 - up.min()) * n / s - 0.5))
        c0 = int(np.floor((right.min() + s / 2) * n / s - 0.5))
        c1 = int(np.ceil((right.max() + s / 2) * n / s - 0.5))
        return max(r0, 0), min(r1, n - 1), max(c0, 0), min(c1, n - 1)

    def rasterise(self, hulls: list[tuple[Hull, int]]) -> tuple[np.ndarray, np.ndarray]:
        """Labels (n, n) of the top-most of world-frame ``hulls`` at each pixel, and its height."""
        n = self.resolution
        labels = np.zeros((n, n), dtype=np.int8)
        top = np.full((n, n), -np.inf)
        for hull, label in hulls:
            r0, r1, c0, c1 = self._pixel_range(hull.vertices[:, :2])
            if r0 > r1 or c0 > c1:
                continue  # outside the window
            px = self.pixel_x[r0 : r1 + 1, c0 : c1 + 1].ravel()
            py = self.pixel_y[r0 : r1 + 1, c0 : c1 + 1].ravel()
            nx, ny, nz = hull.normals[:, 0:1], hull.normals[:, 1:2], hull.normals[:, 2]
            rest = hull.offsets[:, None] - nx * px - ny * py  # nz * z <= rest, per plane, per pixel
            up_, down_ = nz > EPS_NZ, nz < -EPS_NZ
            z_top = (rest[up_] / nz[up_, None]).min(axis=0) if up_.any() else np.full(px.shape, np.inf)
            z_bot = (rest[down_] / nz[down_, None]).max(axis=0) if down_.any() else np.full(px.shape, -np.inf)
            side = ~(up_ | down_)
            inside = z_bot <= z_top
            if side.any():
                inside &= (rest[side] >= -1e-9).all(axis=0)
            sub_top = top[r0 : r1 + 1, c0 : c1 + 1].ravel()
            win = inside & (z_top > sub_top)
            if win.any():
                idx = np.flatnonzero(win)
                rows, cols = r0 + idx // (c1 - c0 + 1), c0 + idx % (c1 - c0 + 1)
                top[rows, cols] = z_top[idx]
                labels[rows, cols] = label
        return labels, top

    def tiny_renderer_matrices(self, height: float = 100.0):
        """View and projection matrices that give TinyRenderer (nearly) this camera.

        TinyRenderer draws nothing through an orthographic projection matrix, so the
        reference camera is a perspective one far above the table with a narrow field of
        view: at 100 m the scale changes by under 1 % over the arm's height.
        """
        ox, oy = self._origin
        view = _look_at(np.array([ox, oy, height]), np.array([ox, oy, 0.0]), np.r_[self._up_axis, 0.0])
        f = height / (self.size / 2)
        near, far = height - 3.0, height + 3.0
        proj = np.array(
            [
                [f, 0, 0, 0],
                [0, f, 0, 0],
                [0, 0, -(far + near) / (far - near), -2 * far * near / (far - near)],
                [0, 0, -1, 0],
            ]
        )
        return list(view.T.ravel()), list(proj.T.ravel())  # column-major, as OpenGL wants


def _look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    f = target - eye
    f /= np.linalg.norm(f)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


EPS_NZ = 1e-9


def _raster(planes, pstart, verts, vstart, labels, rots, pos, pixel_x, pixel_y, frame, out, top):
    """The fast version of :meth:`PlanView.rasterise` (compiled by Numba; same arithmetic).

    Per piece: move its vertices and planes to the world, bound the pixels under it, and clip
    the vertical line through each pixel centre against its planes, stopping at the first
    plane that shows the line misses the body.
    """
    n = out.shape[0]
    ox, oy, ux, uy, rx, ry, size = frame[0], frame[1], frame[2], frame[3], frame[4], frame[5], frame[6]
    for k in range(labels.shape[0]):
        r = rots[k]
        t = pos[k]
        umin, umax, rmin, rmax = np.inf, -np.inf, np.inf, -np.inf
        for v in range(vstart[k], vstart[k + 1]):
            wx = r[0, 0] * verts[v, 0] + r[0, 1] * verts[v, 1] + r[0, 2] * verts[v, 2] + t[0] - ox
            wy = r[1, 0] * verts[v, 0] + r[1, 1] * verts[v, 1] + r[1, 2] * verts[v, 2] + t[1] - oy
            u = wx * ux + wy * uy
            w = wx * rx + wy * ry
            umin, umax, rmin, rmax = min(umin, u), max(umax, u), min(rmin, w), max(rmax, w)
        r0 = max(int(np.floor((size / 2 - umax) * n / size - 0.5)), 0)
        r1 = min(int(np.ceil((size / 2 - umin) * n / size - 0.5)), n - 1)
        c0 = max(int(np.floor((rmin + size / 2) * n / size - 0.5)), 0)
        c1 = min(int(np.ceil((rmax + size / 2) * n / size - 0.5)), n - 1)
        if r0 > r1 or c0 > c1:
            continue
        m = pstart[k + 1] - pstart[k]
        wp = np.empty((m, 4))
        for i in range(m):
            p = planes[pstart[k] + i]
            for a in range(3):
                wp[i, a] = r[a, 0] * p[0] + r[a, 1] * p[1] + r[a, 2] * p[2]
            wp[i, 3] = p[3] + wp[i, 0] * t[0] + wp[i, 1] * t[1] + wp[i, 2] * t[2]
        lab = labels[k]
        for row in range(r0, r1 + 1):
            for col in range(c0, c1 + 1):
                x = pixel_x[row, col]
                y = pixel_y[row, col]
                z_top, z_bot = np.inf, -np.inf
                hit = True
                for i in range(m):
                    rest = wp[i, 3] - wp[i, 0] * x - wp[i, 1] * y
                    nz = wp[i, 2]
                    if nz > EPS_NZ:
                        z_top = min(z_top, rest / nz)
                    elif nz < -EPS_NZ:
                        z_bot = max(z_bot, rest / nz)
                    elif rest < -1e-9:
                        hit = False
                        break
                    if z_bot > z_top:
                        hit = False
                        break
                if hit and z_top > top[row, col]:
                    top[row, col] = z_top
                    out[row, col] = lab


@functools.lru_cache(maxsize=1)
def _kernel():
    import numba  # compiled on first use, cached on disk beside this file

    return numba.njit(cache=True, nogil=True)(_raster)
