"""Vectorisation of raster map elements: skeleton paths, iterative RDP, crosswalk
contours, joining of dashed dividers, removal of dividers along other elements, clipping.

Geometry here is in continuous pixel coordinates (row, col) of the raster it came
from, pixel centres at k + 0.5 as in mapping.conventions.BevGrid, as float64 (N, 2)
arrays. Polylines are open; polygons are closed (first point == last point). Every
size is in pixels of that raster.
"""

from __future__ import annotations

import cv2
import numpy as np
import shapely
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components

# Forward half of the 8-neighbourhood: each undirected pixel edge is found once.
_FORWARD = ((0, 1), (1, -1), (1, 0), (1, 1))


def _pixel_graph(skel: np.ndarray) -> tuple[np.ndarray, csr_matrix]:
    """Skeleton pixels (N, 2) int (row, col) and their symmetric 8-adjacency (N, N)."""
    coords = cv2.findNonZero(skel.view(np.uint8)).reshape(-1, 2)[:, ::-1]  # 10x faster than argwhere
    n = len(coords)
    lo = coords.min(0)
    local = coords - lo + 1  # one pixel of padding: neighbour lookups stay in bounds
    index = np.full(tuple(local.max(0) + 2), -1, np.int64)
    index[local[:, 0], local[:, 1]] = np.arange(n)
    src, dst = [], []
    for dr, dc in _FORWARD:
        j = index[local[:, 0] + dr, local[:, 1] + dc]
        hit = j >= 0
        src.append(np.flatnonzero(hit))
        dst.append(j[hit])
    s, d = np.concatenate(src), np.concatenate(dst)
    graph = csr_matrix((np.ones(2 * len(s), np.int8), (np.r_[s, d], np.r_[d, s])), shape=(n, n))
    return coords, graph


def _split(nodes: np.ndarray, labels: np.ndarray, min_size: float) -> list[np.ndarray]:
    """Node sets per component label, without those smaller than min_size."""
    order = np.argsort(labels, kind="stable")
    groups = np.split(nodes[order], np.cumsum(np.bincount(labels))[:-1])
    return [g for g in groups if len(g) >= min_size]


def _longest_path(graph: csr_matrix) -> np.ndarray:
    """Node indices of the path between the two ends of a double BFS from node 0
    (the longest path on a tree, a long one on a skeleton with small loops)."""
    order = breadth_first_order(graph, 0, directed=True, return_predecessors=False)
    a = order[-1]
    order, pred = breadth_first_order(graph, a, directed=True, return_predecessors=True)
    path = [order[-1]]
    while path[-1] != a:
        path.append(pred[path[-1]])
    return np.asarray(path)


def skeleton_paths(skel: np.ndarray, min_branch_px: float, min_path_px: float | None = None) -> list[np.ndarray]:
    """Ordered polylines (pixel centres) of a one-pixel-wide skeleton.

    Per connected component, the longest path is taken out; what remains splits into
    new pieces that are treated the same way (so branches of a Y become their own
    lines). A component's first path is kept if it has >= min_path_px pixels (default:
    min_branch_px), a branch if it has >= min_branch_px. Unlike the reference, a short
    piece does not end the search in the rest of the component.
    """
    if not skel.any():
        return []
    min_path_px = min_branch_px if min_path_px is None else min_path_px
    coords, graph = _pixel_graph(skel)
    _, labels = connected_components(graph, directed=True, connection="weak")
    stack = [(g, True) for g in _split(np.arange(len(coords)), labels, min_path_px)]
    paths = []
    while stack:
        nodes, first = stack.pop()
        sub = graph[nodes][:, nodes]
        path = _longest_path(sub)
        if len(path) < (min_path_px if first else min_branch_px):
            continue
        paths.append(coords[nodes[path]] + 0.5)
        rest = np.ones(len(nodes), bool)
        rest[path] = False
        if rest.sum() >= min_branch_px:
            _, lab = connected_components(sub[rest][:, rest], directed=True, connection="weak")
            stack.extend((g, False) for g in _split(nodes[rest], lab, min_branch_px))
    return paths


def simplify(points: np.ndarray, max_points: int, eps: float, step: float, closed: bool = False) -> np.ndarray:
    """Iterative Ramer-Douglas-Peucker (cv2.approxPolyDP) to at most max_points points.

    Tolerances eps, eps + step, eps + 2 step, ... are applied to the original points
    (the paper's eps_t = eps_1 t with step = eps), until the result fits; a closed
    result counts its repeated first point. Returns float64 (M, 2), closed if asked.
    """
    pts = np.asarray(points, np.float64)
    if closed and len(pts) > 1 and np.array_equal(pts[0], pts[-1]):
        pts = pts[:-1]
    budget = max_points - 1 if closed else max_points
    curve = pts.astype(np.float32).reshape(-1, 1, 2)
    tol = eps
    while True:
        out = cv2.approxPolyDP(curve, tol, closed).reshape(-1, 2)
        if len(out) <= budget:
            break
        tol += step
    out = out.astype(np.float64)
    return np.vstack([out, out[:1]]) if closed else out


def _polygon_parts(geom: shapely.Geometry, min_area: float) -> list[shapely.Polygon]:
    parts = shapely.get_parts(shapely.make_valid(geom))
    return [p for p in parts if isinstance(p, shapely.Polygon) and p.area > min_area]


def region_polygons(region: np.ndarray, max_points: int, eps: float, step: float, min_area: float) -> list[np.ndarray]:
    """Closed polygons of a binary region: outer borders by Suzuki-Abe border following
    (cv2.findContours), iterative RDP, then repaired (RDP can make a ring cross itself)
    and kept where their area exceeds min_area."""
    contours, _ = cv2.findContours(region.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = []
    for contour in contours:
        rc = contour.reshape(-1, 2)[:, ::-1] + 0.5  # OpenCV gives (x = col, y = row)
        if len(rc) < 3:
            continue
        ring = simplify(rc, max_points, eps, step, closed=True)
        if len(ring) < 4:
            continue
        for part in _polygon_parts(shapely.Polygon(ring), min_area):
            pts = np.asarray(part.exterior.coords)
            out.append(pts if len(pts) <= max_points else simplify(pts, max_points, eps, step, closed=True))
    return out


def _end_directions(path: np.ndarray, tangent_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Outward unit directions at the start and at the end of a polyline: the principal
    axis of its last ~tangent_px pixels, pointing out (a chord to the last pixel would
    tilt by the one-pixel hooks a thinned line ends with)."""
    m = int(min(len(path), max(3, round(tangent_px))))
    out = []
    for pts in (path[:m], path[-m:][::-1]):  # ordered from the end inwards
        centred = pts - pts.mean(0)
        axis = np.linalg.svd(centred, full_matrices=False)[2][0]
        out.append(axis if axis @ (pts[0] - pts[-1]) >= 0 else -axis)
    return out[0], out[1]


def _segment_passable(a: np.ndarray, b: np.ndarray, passable: np.ndarray) -> bool:
    n = int(np.ceil(np.linalg.norm(b - a))) + 1
    rc = np.floor(a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)).astype(int)
    h, w = passable.shape
    inside = (rc[:, 0] >= 0) & (rc[:, 0] < h) & (rc[:, 1] >= 0) & (rc[:, 1] < w)
    return bool(inside.all() and passable[rc[:, 0], rc[:, 1]].all())


def join_collinear(
    paths: list[np.ndarray], passable: np.ndarray, max_gap: float, max_angle_deg: float, tangent_px: float
) -> list[np.ndarray]:
    """Join polylines end to end across gaps (the dashes of one dashed line).

    Two ends are joined when they are at most max_gap apart, the gap lies within
    max_angle_deg of straight ahead of both ends (for gaps shorter than tangent_px,
    where that direction is noise: when the ends point at each other), and every pixel
    under the straight bridge is `passable` (observed road, so no bridge crosses a
    crosswalk, the outside or the mask). Closest pairs first; no cycles.
    """
    if max_gap <= 0 or len(paths) < 2:
        return list(paths)
    dirs = [_end_directions(p, tangent_px) for p in paths]
    pts = np.array([p[[0, -1]] for p in paths]).reshape(-1, 2)  # end e of path i at 2 i + e
    tang = np.array(dirs).reshape(-1, 2)
    owner = np.repeat(np.arange(len(paths)), 2)
    cos_max = np.cos(np.radians(max_angle_deg))
    gap = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    cand = []
    for i, j in zip(*np.nonzero(np.triu((gap <= max_gap) & (owner[:, None] != owner[None]), 1))):
        d = gap[i, j]
        if d >= tangent_px:
            u = (pts[j] - pts[i]) / d
            ok = tang[i] @ u >= cos_max and -(tang[j] @ u) >= cos_max
        else:
            ok = -(tang[i] @ tang[j]) >= cos_max
        if ok and _segment_passable(pts[i], pts[j], passable):
            cand.append((d, i, j))
    root = list(range(len(paths)))

    def find(x: int) -> int:
        while root[x] != x:
            root[x] = root[root[x]]
            x = root[x]
        return x

    link: dict[int, int] = {}
    for _, i, j in sorted(cand):
        if i in link or j in link or find(owner[i]) == find(owner[j]):
            continue
        link[i], link[j] = j, i
        root[find(owner[i])] = find(owner[j])
    out, used = [], np.zeros(len(paths), bool)
    for start in range(2 * len(paths)):  # chains start at an end without a link
        if used[start // 2] or start in link:
            continue
        pieces, end = [], start
        while True:
            i, e = divmod(end, 2)
            used[i] = True
            pieces.append(paths[i] if e == 0 else paths[i][::-1])
            if (end ^ 1) not in link:
                break
            end = link[end ^ 1]
        out.append(np.concatenate(pieces))
    return out


def drop_near(
    dividers: list[np.ndarray], lines: list[np.ndarray], polygons: list[np.ndarray], dist: float, fraction: float
) -> list[np.ndarray]:
    """Dividers without those lying for >= fraction of their length within dist of the
    union of `lines` (boundaries) and `polygons` (crosswalk areas)."""
    refs = [shapely.LineString(p) for p in lines] + [shapely.Polygon(p) for p in polygons]
    if not dividers or not refs or dist <= 0:
        return list(dividers)
    near = shapely.union_all(shapely.buffer(refs, dist))
    geoms = [shapely.LineString(p) for p in dividers]
    inside = shapely.length(shapely.intersection(geoms, near))
    keep = inside < fraction * shapely.length(geoms)
    return [p for p, k in zip(dividers, keep) if k]


def clip_lines(lines: list[np.ndarray], box: tuple[float, float, float, float]) -> list[np.ndarray]:
    """Polylines cut to the box (row_min, col_min, row_max, col_max); a line may leave in pieces."""
    window = shapely.box(*box)
    out = []
    for p in lines:
        for part in shapely.get_parts(shapely.intersection(shapely.LineString(p), window)):
            if isinstance(part, shapely.LineString) and part.length > 0:
                out.append(np.asarray(part.coords))
    return out


def clip_polygons(
    polygons: list[np.ndarray], box: tuple[float, float, float, float], min_area: float
) -> list[np.ndarray]:
    """Closed polygons cut to the box; parts of area <= min_area are dropped."""
    window = shapely.box(*box)
    out = []
    for p in polygons:
        for part in _polygon_parts(shapely.intersection(shapely.Polygon(p), window), min_area):
            out.append(np.asarray(part.exterior.coords))
    return out
