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

That is :meth:`PlanView.rasterise`, the readable version; :meth:`PlanView.capture` runs the
fast one (``raster.py``, compiled by Numba), which gives the same image with less work.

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
EPS_NZ = 1e-9  # a facet whose normal's z is within this of 0 is vertical: it bounds the line sideways


@dataclass(frozen=True)
class Hull:
    """A convex body in its own frame: vertices (V, 3), facet planes ``normals . x <= offsets``
    and edges (E, 4): two vertex indices and the two facet planes that meet there."""

    vertices: np.ndarray
    normals: np.ndarray
    offsets: np.ndarray
    edges: np.ndarray

    def transformed(self, rot: np.ndarray, pos: np.ndarray) -> "Hull":
        normals = self.normals @ rot.T
        return Hull(self.vertices @ rot.T + pos, normals, self.offsets + normals @ pos, self.edges)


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
    _, keep, group = np.unique(key, axis=0, return_index=True, return_inverse=True)
    kept = np.sort(keep)
    plane_of = np.searchsorted(kept, keep)[group.ravel()]  # each triangle's plane, among those kept
    used = np.unique(np.array(faces).ravel())
    vertex_of = {int(v): k for k, v in enumerate(used)}
    sides: dict[tuple[int, int], list[int]] = {}
    for f, face in enumerate(faces):
        for k in range(3):
            e = (min(face[k], face[(k + 1) % 3]), max(face[k], face[(k + 1) % 3]))
            sides.setdefault(e, []).append(int(plane_of[f]))
    edges = [(vertex_of[e[0]], vertex_of[e[1]], pa, pb) for e, (pa, pb) in sides.items() if pa != pb]
    return Hull(pts[used], normals[kept], offsets[kept], np.array(edges, dtype=np.int64).reshape(-1, 4))


def box_hull(half_extents) -> Hull:
    h = np.asarray(half_extents, dtype=np.float64)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
    normals = np.vstack([np.eye(3), -np.eye(3)])  # planes +x, +y, +z, -x, -y, -z
    bits = (4, 2, 1)  # corner index bit of each axis
    edges = []
    for a in range(3):
        others = [b for b in range(3) if b != a]
        for c in range(8):
            if not c & bits[a]:
                pa, pb = (b if c & bits[b] else 3 + b for b in others)
                edges.append((c, c | bits[a], pa, pb))
    return Hull(corners, normals, np.r_[h, h], np.array(edges, dtype=np.int64))


@functools.lru_cache(maxsize=64)
def _obj_hull(path: str, scale: tuple) -> Hull:
    verts = []
    with open(path) as fh:
        for line in fh:
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
    return convex_hull(np.array(verts) * np.asarray(scale))


def quat_matrices(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of PyBullet quaternions (N, 4) (x, y, z, w)."""
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    out = np.empty((len(q), 3, 3))
    out[:, 0, 0], out[:, 0, 1], out[:, 0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)
    out[:, 1, 0], out[:, 1, 1], out[:, 1, 2] = 2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)
    out[:, 2, 0], out[:, 2, 1], out[:, 2, 2] = 2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)
    return out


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
        self._packed: dict = {}
        self._index = None
        self.set_misalignment()

    # -- the scene -------------------------------------------------------------------

    def add_body(self, client, body: int, label: int) -> None:
        self.pieces.extend(body_pieces(client, body, label))
        self._packed, self._index = {}, None

    def remove_body(self, body: int) -> None:
        self.pieces = [pc for pc in self.pieces if pc.body != body]
        self._packed, self._index = {}, None

    def _pack(self, skip: int | None = None):
        """The planes and vertices of every piece (but those labelled ``skip``) in flat arrays,
        the form the kernel reads, and which pieces they are (None: all of them)."""
        if skip not in self._packed:
            kept = [k for k, pc in enumerate(self.pieces) if pc.label != skip]
            keep = None if len(kept) == len(self.pieces) else np.array(kept, dtype=np.int64)
            pieces = [self.pieces[k] for k in kept]
            planes = [np.c_[pc.hull.normals, pc.hull.offsets] for pc in pieces]
            verts = [pc.hull.vertices for pc in pieces]
            edges = [pc.hull.edges for pc in pieces]
            self._packed[skip] = keep, (
                np.ascontiguousarray(np.vstack(planes)),
                np.r_[0, np.cumsum([len(p) for p in planes])].astype(np.int64),
                np.ascontiguousarray(np.vstack(verts)),
                np.r_[0, np.cumsum([len(v) for v in verts])].astype(np.int64),
                np.array([pc.label for pc in pieces], dtype=np.int8),
                np.ascontiguousarray(np.vstack(edges)),
                np.r_[0, np.cumsum([len(e) for e in edges])].astype(np.int64),
            )
        return self._packed[skip]

    def poses(self, client) -> tuple[np.ndarray, np.ndarray]:
        """World rotation (P, 3, 3) and position (P, 3) of each piece's link frame, from PyBullet."""
        if self._index is None:
            index: dict[int, tuple] = {}
            for k, pc in enumerate(self.pieces):
                index.setdefault(pc.body, ([], []))[0 if pc.link < 0 else 1].append(k)
            self._index = {body: (np.array(base, dtype=np.int64), np.array(moving, dtype=np.int64),
                                  [self.pieces[k].link for k in moving])
                           for body, (base, moving) in index.items()}
        rots = np.empty((len(self.pieces), 3, 3))
        pos = np.empty((len(self.pieces), 3))
        for body, (base, moving, links) in self._index.items():
            if len(base):
                p, q = client.getBasePositionAndOrientation(body)
                rots[base], pos[base] = quat_matrix(q), p
            if len(moving):
                wanted = sorted(set(links))
                states = dict(zip(wanted, client.getLinkStates(body, wanted, computeForwardKinematics=1)))
                rots[moving] = quat_matrices(np.array([states[link][1] for link in links]))
                pos[moving] = [states[link][0] for link in links]
        return rots, pos

    # -- the camera ------------------------------------------------------------------

    def set_misalignment(self, shift=(0.0, 0.0), rotation: float = 0.0) -> None:
        if getattr(self, "_aim", None) == (tuple(shift), rotation):
            return  # as it is (every reset restates it)
        self._aim = (tuple(shift), rotation)
        self.shift = np.asarray(shift, dtype=np.float64)
        self.rotation = float(rotation)
        n, s = self.resolution, self.size
        c, si = np.cos(self.rotation), np.sin(self.rotation)
        self._up_axis = np.array([c, si])  # image "up": +x (away from the robot), rotated
        self._right_axis = np.array([si, -c])  # image "right": -y, rotated likewise
        # The window's centre is the centre of pixel (n/2, n/2), not a pixel corner: the block's
        # nominal place and the symmetric start pose then lie mid-pixel, where a rounding error
        # in the pose cannot flip a whole line of pixels from one side of an edge to the other.
        # (+x up, -y right, before any rotation: a turned camera turns about the same point.)
        self._origin = self.center + self.shift + 0.5 * (s / n) * np.array([1.0, 1.0]) * (n % 2 == 0)
        up = s / 2 - (np.arange(n) + 0.5) * s / n
        right = (np.arange(n) + 0.5) * s / n - s / 2
        self.pixel_x = self._origin[0] + up[:, None] * self._up_axis[0] + right[None, :] * self._right_axis[0]
        self.pixel_y = self._origin[1] + up[:, None] * self._up_axis[1] + right[None, :] * self._right_axis[1]
        self._frame = np.r_[self._origin, self._up_axis, self._right_axis, s].astype(np.float64)

    def capture(self, client, sticks: np.ndarray | None = None, radius: float = 0.5) -> np.ndarray:
        """Labels (n, n) of the top-most body at each pixel centre (the fast kernel)."""
        return self.capture_at(*self.poses(client), sticks=sticks, radius=radius)

    def capture_at(self, rots: np.ndarray, pos: np.ndarray, sticks: np.ndarray | None = None,
                   radius: float = 0.5) -> np.ndarray:
        """:meth:`capture` with the pieces' frames given (rotations (P, 3, 3), positions (P, 3)),
        where the caller has them (the kinematic arm's own forward kinematics).

        With ``sticks`` (S, 2, 3), the arm is drawn as those line segments (world end points)
        instead of its hulls, as the paper's display drew its arm: a pixel whose centre is
        within ``radius`` pixels of a segment's plan is arm, unless it is block (a drawn line
        hides no body)."""
        from slearn.services.world.raster import draw_sticks, kernel

        out = np.zeros((self.resolution, self.resolution), dtype=np.int8)
        keep, packed = self._pack(None if sticks is None else ARM)
        if keep is not None:  # the frames of the pieces drawn (no copy on the hull drawing's path)
            rots, pos = rots[keep], pos[keep]
        kernel()(*packed, rots, pos, self.pixel_x, self.pixel_y, self._frame, out)
        if sticks is not None:
            draw_sticks()(self.stick_pixels(sticks), float(radius), out, ARM, BLOCK)
        return out

    def stick_pixels(self, sticks: np.ndarray) -> np.ndarray:
        """Segments (S, 2, 3) in world coordinates as (S, 4): row and column of each end, in
        pixel units (pixel (r, c) has its centre at (r, c))."""
        rel = np.asarray(sticks, dtype=np.float64)[:, :, :2] - self._origin
        n, s = self.resolution, self.size
        rows = (s / 2 - rel @ self._up_axis) * n / s - 0.5
        cols = (rel @ self._right_axis + s / 2) * n / s - 0.5
        return np.ascontiguousarray(np.c_[rows[:, 0], cols[:, 0], rows[:, 1], cols[:, 1]])

    def draw_sticks_reference(self, labels: np.ndarray, sticks: np.ndarray, radius: float = 0.5) -> np.ndarray:
        """:meth:`capture_at`'s stick drawing by plain NumPy over every pixel: the readable
        version, for tests."""
        out = labels.copy()
        rr, cc = np.mgrid[0 : self.resolution, 0 : self.resolution].astype(np.float64)
        for r0, c0, r1, c1 in self.stick_pixels(sticks):
            dr, dc = r1 - r0, c1 - c0
            t = np.clip(((rr - r0) * dr + (cc - c0) * dc) / max(dr * dr + dc * dc, 1e-12), 0.0, 1.0)
            near = (rr - r0 - t * dr) ** 2 + (cc - c0 - t * dc) ** 2 <= radius * radius
            out[near & (out != BLOCK)] = ARM
        return out

    def draw_marker(self, labels: np.ndarray, centre, radius: float, invert: tuple[int, ...] = ()) -> np.ndarray:
        """Mark as block, in ``labels`` (n, n), every pixel whose centre lies within ``radius``
        pixels of the point ``centre`` (world x, y) on the table, over whatever is seen there:
        the block as a marker the camera always sees. The pixel centres are the camera's, so a
        misaligned camera sees the marker where it sees the block.

        With ``invert`` (the labels that count as seen), the disc is drawn as a negative
        instead: a pixel inside it is block where nothing of ``invert`` is seen and table where
        something is, so that a hand over the marker turns its pixels off."""
        reach = float(radius) * self.size / self.resolution
        inside = (self.pixel_x - centre[0]) ** 2 + (self.pixel_y - centre[1]) ** 2 <= reach * reach
        if invert:
            labels[inside] = np.where(np.isin(labels[inside], invert), TABLE, BLOCK)
        else:
            labels[inside] = BLOCK
        return labels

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

